"""Importers of the shared calibrations: Middlebury *_par.txt and Qualisys .qca.txt."""

from __future__ import annotations

import logging
from pathlib import Path

import cv2
import numpy as np
import pytest

from viewsynth.camera import CalibrationError
from viewsynth.importers import load_calibration, read_qualisys_qca
from viewsynth.imageio import write_image
from viewsynth.video import read_video_frame

pytestmark = pytest.mark.unit

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"
DINO = DATA / "multiview" / "dinoSparseRing"
P2S = DATA / "person" / "pose2sim_4cam"
QCA = P2S / "calibration" / "Calib.qca.txt"

needs_dino = pytest.mark.skipif(not (DINO / "dinoSR_par.txt").is_file(), reason=f"shared data {DINO} is absent")
needs_p2s = pytest.mark.skipif(not QCA.is_file(), reason=f"shared data {P2S} is absent")


def video_frame(cam: str, index: int = 30) -> np.ndarray:
    return read_video_frame(P2S / "videos" / f"{cam}.mp4", index)[0]


@needs_dino
def test_middlebury_par_matches_the_file_and_projects_onto_the_object():
    par = DINO / "dinoSR_par.txt"
    cams = load_calibration(par)  # dispatches to read_middlebury_par
    assert len(cams) == 16 and "dinoSR0008" in cams
    assert all(c.image_size_wh == (640, 480) for c in cams.values())
    # against the raw numbers of the file: x ~ K [R t] X
    line = par.read_text().splitlines()[8].split()
    assert line[0] == "dinoSR0008.png"
    v = np.array([float(x) for x in line[1:]])
    P = v[:9].reshape(3, 3) @ np.hstack([v[9:18].reshape(3, 3), v[18:21, None]])
    X = np.array([-0.025, 0.025, -0.02])  # the centre of the dino's bounding box (README)
    x = P @ np.append(X, 1)
    uv, z = cams["dinoSR0008"].project(X[None])
    np.testing.assert_allclose(uv[0], x[:2] / x[2], atol=1e-9)
    assert z[0] > 0
    # the object's centre lands on the (bright) object, not on the black background
    good = (DINO / "dinoSR_good_silhouette_images.txt").read_text().split()
    on_object = 0
    for name in good:
        cam = cams[Path(name).stem]
        (u, v_), = cam.project(X[None])[0]
        img = cv2.imread(str(DINO / name), cv2.IMREAD_GRAYSCALE)
        patch = img[int(v_) - 3:int(v_) + 4, int(u) - 3:int(u) + 4]
        on_object += int(patch.size > 0 and patch.mean() > 0.19 * 255)
    assert on_object >= 0.8 * len(good)


@needs_p2s
def test_qualisys_formula_and_width_warning(caplog):
    sizes = {"cam01": (1080, 1920), "cam02": (1080, 1920), "cam03": (1088, 1920), "cam04": (1088, 1920)}
    with caplog.at_level(logging.WARNING, logger="viewsynth.importers"):
        cams = load_calibration(QCA, image_sizes_wh=sizes)
    warned = " ".join(r.getMessage() for r in caplog.records)
    assert "cam01" in warned and "cam02" in warned and "cam03" not in warned and "1088" in warned
    assert cams["cam01"].image_size_wh == (1080, 1920) and cams["cam03"].image_size_wh == (1088, 1920)
    c1 = cams["cam01"]
    assert c1.K[0, 0] == pytest.approx(107599.671875 / 64) and c1.K[0, 2] == pytest.approx(34110.316406 / 64)
    np.testing.assert_allclose(c1.center, [1.4602323709212087, -1.9091590482454608, 1.8965058524092062], atol=1e-9)
    for c in cams.values():
        assert np.linalg.det(c.R) == pytest.approx(1.0)
        assert c.R[2] @ (np.array([0.0, 0, 1.0]) - c.center) > 0  # every camera looks at the capture volume
        assert -c.R[1] @ [0, 0, 1] > 0.7  # world Z is up in the images
    # without the real sizes: the declared 1088 px, no warning needed
    assert read_qualisys_qca(QCA)["cam01"].image_size_wh == (1088, 1920)
    # the other width policies
    centred = read_qualisys_qca(QCA, image_sizes_wh=sizes, width_policy="center")
    assert centred["cam01"].K[0, 2] == pytest.approx(c1.K[0, 2] - 4)


@needs_p2s
def test_qualisys_cameras_triangulate_the_cap():
    """The person's cyan cap, found in frame 30 of each video, triangulated from the four
    calibrated cameras, reprojects within 25 px (the data notes: 7-20 px) at a head's height."""
    imgs = {c: video_frame(c) for c in ("cam01", "cam02", "cam03", "cam04")}
    cams = read_qualisys_qca(QCA, image_sizes_wh={c: (im.shape[1], im.shape[0]) for c, im in imgs.items()})
    cents = {}
    for c, im in imgs.items():
        hsv = cv2.cvtColor(im, cv2.COLOR_RGB2HSV)
        m = cv2.inRange(hsv, (80, 120, 80), (100, 255, 255))
        n, _, stats, cen = cv2.connectedComponentsWithStats(m)
        assert n > 1, f"no cyan cap found in {c}"
        cents[c] = cen[1 + np.argmax(stats[1:, cv2.CC_STAT_AREA])]
    A = []
    for c, uv in cents.items():
        P = cams[c].P
        A += [uv[0] * P[2] - P[0], uv[1] * P[2] - P[1]]
    X = np.linalg.svd(np.array(A))[2][-1]
    X = X[:3] / X[3]
    assert 1.2 < X[2] < 2.0  # metres above the floor
    for c in cams:
        uv, _ = cams[c].project(X[None])
        assert np.linalg.norm(uv[0] - cents[c]) < 25, c


def test_bad_files_raise_calibration_error(tmp_path):
    bad = tmp_path / "x_par.txt"
    bad.write_text("2\nview1.png 1 2 3\n")
    with pytest.raises(CalibrationError, match="header says 2 views"):
        load_calibration(bad)
    bad.write_text("1\nview1.png 1 2 3\n")
    with pytest.raises(CalibrationError, match="21 numbers"):
        load_calibration(bad)
    q = tmp_path / "c.qca.txt"
    q.write_text("<calibration><cameras/></calibration>")
    with pytest.raises(CalibrationError, match="no <cameras><camera>"):
        load_calibration(q)
    q.write_text("not xml")
    with pytest.raises(CalibrationError, match="not a readable Qualisys"):
        load_calibration(q)


@needs_p2s
def test_pose2sim_known_calibration_foreground_is_the_person(tmp_path):
    """Known-calibration path with the subject's silhouettes: the foreground cylinder stands on the
    person, whose cap (found by colour, triangulated) is at its top."""
    from pipeline.geometry import process_shot
    from viewsynth.segment import ModelError, make_segmenter

    try:
        seg = make_segmenter("selfie")
    except ModelError as exc:
        pytest.skip(f"no person segmentation model: {exc}")
    frames = tmp_path / "shot" / "frames"
    frames.mkdir(parents=True)
    imgs = {}
    for c in ("cam01", "cam02", "cam03", "cam04"):
        imgs[c] = video_frame(c)
        write_image(frames / f"{c}.jpg", imgs[c])
    geo = process_shot(tmp_path / "shot", calibration=QCA, segmenter=seg)
    assert geo.layout == "ring" and geo.source == "calibration"
    assert geo.cameras["cam01"].image_size_wh == (1080, 1920)  # the real width, not the declared 1088
    cams = geo.cameras
    cents = {}
    for c, im in imgs.items():
        m = cv2.inRange(cv2.cvtColor(im, cv2.COLOR_RGB2HSV), (80, 120, 80), (100, 255, 255))
        n, _, stats, cen = cv2.connectedComponentsWithStats(m)
        cents[c] = cen[1 + np.argmax(stats[1:, cv2.CC_STAT_AREA])]
    A = []
    for c, uv in cents.items():
        A += [uv[0] * cams[c].P[2] - cams[c].P[0], uv[1] * cams[c].P[2] - cams[c].P[1]]
    X = np.linalg.svd(np.array(A))[2][-1]
    cap = X[:3] / X[3]
    cyl = geo.cylinder
    rel = cap - cyl.center
    horiz = np.linalg.norm(rel - (rel @ cyl.axis) * cyl.axis)
    assert horiz < cyl.radius + 0.15  # the cap is over the cylinder
    assert cyl.radius < 0.8 and cyl.half_height < 1.2  # a person, not the room
    fg = geo.points[geo.labels == 1]
    assert np.median(np.linalg.norm((fg - cap)[:, :2], axis=1)) < 0.6  # F gathers around the person
