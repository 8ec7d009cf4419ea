"""Shared fixtures: the shared data folder and helpers to run a rig of real processes."""

from __future__ import annotations

import contextlib
from pathlib import Path

import pytest

SHARED_DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"


@pytest.fixture(scope="session")
def shared_data() -> Path:
    if not SHARED_DATA.is_dir():
        pytest.skip(f"shared data folder {SHARED_DATA} is absent")
    return SHARED_DATA


def node_args(endpoint: str, data: Path, node_id: str, rig: str = "rig"):
    """A ``NodeOptions`` of a client node on an explicit loopback endpoint, scouting off."""
    from nodes.runtime.options import NodeOptions

    return NodeOptions(rig=rig, mode="client", connect=(endpoint,), node_id=node_id, data=str(data))


@contextlib.contextmanager
def tool_node(endpoint: str, data: Path, node_id: str = "test-tool"):
    from nodes.runtime import Node

    with Node(node_args(endpoint, data, node_id), "tool") as node:
        yield node


@contextlib.contextmanager
def sim_rig(tmp: Path, n_cameras: int, camera_cmd, host_extra: tuple[str, ...] = ()):
    """A host and ``n_cameras`` camera processes on a free loopback port, synchronised, with a tool
    node: yields ``{tmp, endpoint, data, procs, node, client, host_cmd}``; stops them all after.

    ``camera_cmd(endpoint, i)`` is camera ``i``'s command line.
    """
    from nodes.runtime.procs import ProcessGroup, free_port, freezeframe_cmd, port_listening, wait_for
    from nodes.shoot import RigClient

    data = tmp / "data"
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    procs = ProcessGroup(tmp / "logs")
    host_cmd = freezeframe_cmd("host", "--listen", endpoint, "--data", str(data), *host_extra)
    try:
        procs.start("host", host_cmd)
        assert wait_for(lambda: port_listening(endpoint), 30), procs.log_tail("host")
        for i in range(n_cameras):
            procs.start(f"cam{i:02d}", camera_cmd(endpoint, i))
        with tool_node(endpoint, data) as node:
            client = RigClient(node)
            assert client.wait_synced(n_cameras, 60), procs.log_tail("host") + procs.log_tail("cam00")
            yield {"tmp": tmp, "endpoint": endpoint, "data": data, "procs": procs, "node": node, "client": client,
                   "host_cmd": host_cmd}
    finally:
        procs.stop_all()


def wait_until(cond, timeout_s: float, what: str) -> None:
    """Wait for ``cond()``; fail the test naming ``what`` when it does not come true in time."""
    from nodes.runtime.procs import wait_for

    if not wait_for(cond, timeout_s, interval_s=0.05):
        raise AssertionError(f"timed out waiting for {what}")


# rerun.ColorModel's values (L, RGB, RGBA, BGR, BGRA) -> channels; a colour model is absent for one channel
RERUN_COLOR_MODEL_CHANNELS = {1: 1, 2: 3, 3: 4, 4: 3, 5: 4}


class RrdContents:
    """What an ``.rrd`` file holds, read back with rerun-sdk's own reader (``rerun.chunk.RrdReader``).

    ``recording_ids``: the ids of its recordings; ``rows``: rows logged per entity path (``/a/b``);
    ``values(entity, column)``: every value of one column (``"Transform3D:translation"``) in file order.
    """

    def __init__(self, path: Path):
        import warnings

        from rerun.chunk import RrdReader

        with warnings.catch_warnings():  # `rerun --save` writes no footer: the reader scans the file, as we want
            warnings.filterwarnings("ignore", message="RRD file has no footer")
            reader = RrdReader(path)
        entries = reader.recordings()
        self.recording_ids = {e.recording_id for e in entries}
        self.rows: dict[str, int] = {}
        self._columns: dict[tuple[str, str], list] = {}
        for entry in entries:
            for chunk in reader.stream(store=entry).to_chunks():
                path_ = str(chunk.entity_path)
                self.rows[path_] = self.rows.get(path_, 0) + chunk.num_rows
                batch = chunk.to_record_batch()
                for name in batch.schema.names:
                    if ":" in name:  # Archetype:component (not the row id or the timelines)
                        self._columns.setdefault((path_, name), []).extend(batch.column(name).to_pylist())

    def values(self, entity: str, column: str) -> list:
        return [v for v in self._columns.get((entity, column), []) if v is not None]

    def pose(self, entity: str):
        """``(R (3, 3), t (3,))`` of the last Transform3D at ``entity`` (Rerun stores the matrix column-major)."""
        import numpy as np

        mats, ts = self.values(entity, "Transform3D:mat3x3"), self.values(entity, "Transform3D:translation")
        assert mats and ts, f"no Transform3D at {entity}: {sorted(self.rows)}"
        return np.asarray(mats[-1][0], float).reshape(3, 3).T, np.asarray(ts[-1][0], float)

    def image_shape(self, entity: str) -> tuple[int, ...]:
        """The numpy shape of the last image logged at ``entity``: (H, W, C), or (H, W) for one channel.

        An encoded JPEG/PNG is decoded here; a raw ``Image``/``SegmentationImage``/``DepthImage``
        is read from its format (width, height, colour model)."""
        import cv2
        import numpy as np

        blobs = self.values(entity, "EncodedImage:blob")
        if blobs:
            img = cv2.imdecode(np.asarray(blobs[-1][0], np.uint8), cv2.IMREAD_UNCHANGED)
            assert img is not None, f"the image at {entity} does not decode"
            return img.shape
        for archetype in ("Image", "SegmentationImage", "DepthImage"):
            formats = self.values(entity, f"{archetype}:format")
            if formats:
                fmt = formats[-1][0]
                channels = RERUN_COLOR_MODEL_CHANNELS.get(fmt["color_model"], 1)
                return (fmt["height"], fmt["width"]) + ((channels,) if channels > 1 else ())
        raise AssertionError(f"no image at {entity}: {sorted(self.rows)}")
