"""Access control: the rig over Zenoh TLS with user/password authentication and ACL on the host's router.

One rig for the module (``freezeframe security init``, then a host and three simulated cameras as
processes, each with its generated ``--zenoh-config``). Shown with real sessions over loopback:
a shot completes, through the whole pipeline too (geometry, texture and renderer as ``worker``);
a node without credentials (no password, a wrong one, plain TCP, another CA)
cannot open a session, so it can neither publish frames nor subscribe to them; a camera with
valid credentials cannot publish under another camera's key, subscribe to frames or read the store.
"""

from __future__ import annotations

import base64
import json
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest
import zenoh

from nodes.runtime.procs import ProcessGroup, free_port, freezeframe_cmd, wait_for
from nodes.runtime import Node, NodeOptions
from nodes.security import access_control, make_ca, write_rig_security
from nodes.shoot import RigClient
from protocol.keys import Keys
from protocol.messages import Frame, FrameAck, Shoot, encode

RUN_CAMS = ["cam00", "cam01", "cam02"]
ALL_CAMS = RUN_CAMS + ["cam03", "cam04"]   # cam03, cam04: credentials only, used by the tests


def secure_args(config: Path, endpoint: str, data: Path, node_id: str) -> NodeOptions:
    return NodeOptions(rig="rig", mode="client", connect=(endpoint,), zenoh_config=str(config), node_id=node_id,
                       data=str(data))


def open_raw(config: dict, endpoint: str) -> zenoh.Session:
    conf = zenoh.Config.from_json5(json.dumps(config))
    conf.insert_json5("connect/endpoints", json.dumps([endpoint]))
    conf.insert_json5("connect/timeout_ms", json.dumps({"client": 2000}))
    conf.insert_json5("connect/exit_on_failure", json.dumps({"client": True}))
    return zenoh.open(conf)


def a_frame(shot: str, cam: str) -> Frame:
    import cv2

    img = np.random.default_rng(0).integers(0, 255, (48, 64, 3), dtype=np.uint8)
    jpeg = cv2.imencode(".jpg", img)[1].tobytes()
    return Frame(shot, cam, jpeg, [64, 48], 0.0, 1, 1, 0, 0, 0)


@pytest.fixture(scope="module")
def rig(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("secure")
    port = free_port()
    sec = write_rig_security(tmp / "security", "rig", ALL_CAMS, port=port)
    endpoint = f"tls/localhost:{port}"
    data = tmp / "data"
    procs = ProcessGroup(tmp / "logs")
    procs.start("host", freezeframe_cmd("host", "--zenoh-config", str(sec.host_config), "--listen",
                                        f"tls/127.0.0.1:{port}", "--data", str(data), "--frame-timeout-s", "4"))
    for i, cam in enumerate(RUN_CAMS):
        procs.start(cam, freezeframe_cmd("camera", "--zenoh-config", str(sec.camera_configs[cam]),
                                         "--connect", endpoint, "--id", cam, "--source", "sim",
                                         "--sim-index", str(i), "--sim-cameras", str(len(RUN_CAMS)),
                                         "--sim-size", "480", "360", "--resync-s", "2", "--data", str(tmp / cam)))
    assert wait_for(lambda: "listening" in procs.log_tail("host", 50), 30), procs.log_tail("host")
    with Node(secure_args(sec.role_configs["operator"], endpoint, data, "op-test"), "tool") as op:
        client = RigClient(op)
        assert client.wait_synced(len(RUN_CAMS), 60), procs.log_tail("host") + procs.log_tail("cam00")
        yield {"sec": sec, "endpoint": endpoint, "data": data, "procs": procs, "op": op, "client": client}
    procs.stop_all()


def shoot(rig):
    client = rig["client"]
    rid = client.request()
    shot = client.wait_shot(rid, 10)
    assert shot is not None, rig["procs"].log_tail("host")
    ready = client.wait_ready(shot.shot, 30)
    assert ready is not None, rig["procs"].log_tail("host")
    return ready


@pytest.mark.unit
def test_acl_block_is_default_deny_and_per_camera():
    acl = access_control("lab", ["cam00", "cam01"])
    assert acl["enabled"] and acl["default_permission"] == "deny"
    by_id = {r["id"]: r for r in acl["rules"]}
    assert "ff/lab/shot/*/frame/cam00" in by_id["cam-cam00-put"]["key_exprs"]
    assert not any("cam01" in k for k in by_id["cam-cam00-put"]["key_exprs"])
    assert "ff/lab/shot/*/frame/web-$*" in by_id["web-put"]["key_exprs"]
    # clips (--capture clip) as frames: a camera puts its own and hears its own acks
    assert "ff/lab/shot/*/clip/cam00" in by_id["cam-cam00-put"]["key_exprs"]
    assert "ff/lab/shot/*/clip-ack/cam00" in by_id["cam-cam00-sub"]["key_exprs"]
    assert "ff/lab/shot/*/clip-ack/cam00" in by_id["cam-cam00-recv"]["key_exprs"]
    assert "ff/lab/shot/*/clip/web-$*" in by_id["web-put"]["key_exprs"]
    assert not any("cam01" in k for k in by_id["cam-cam00-sub"]["key_exprs"])
    # the renderer (a worker) sends each camera's depth to the host; no camera may
    assert "ff/lab/shot/*/depth/*" in by_id["worker-put"]["key_exprs"]
    assert not any("/depth/" in k for k in by_id["cam-cam00-put"]["key_exprs"] + by_id["web-put"]["key_exprs"])
    # nobody may subscribe to frames or clips: they go to the host alone
    for rule in acl["rules"]:
        if "declare_subscriber" in rule["messages"] and "ingress" in rule["flows"]:
            assert not any("/frame/" in k or "/clip/" in k or "/depth/" in k for k in rule["key_exprs"]), rule["id"]
    users = {u for s in acl["subjects"] for u in s["usernames"]}
    assert users == {"cam00", "cam01", "web", "worker", "operator"}


@pytest.mark.process
def test_pipeline_runs_under_access_control(rig):
    """First in the module (no shot pending): the workers' rules suffice for a whole shot to its video."""
    procs, sec, endpoint = rig["procs"], rig["sec"], rig["endpoint"]
    workers = {"geometry": ["geometry", "--id", "geometry"],
               "texture": ["texture", "--id", "texture-1", "--segmenter", "geometry", "--geometry-wait-s", "120"],
               "renderer": ["renderer", "--id", "renderer", "--frames", "30"]}
    for role, cmd in workers.items():
        procs.start(role, freezeframe_cmd(*cmd, "--zenoh-config", str(sec.role_configs["worker"]), "--connect",
                                          endpoint, "--data", str(rig["data"])))
    try:
        ids = {"geometry": "geometry", "texture": "texture-1", "renderer": "renderer"}
        assert wait_for(lambda: all(ids[r] in rig["op"].alive(r) for r in workers), 60), procs.log_tail("texture")
        time.sleep(1.0)
        ready = shoot(rig)
        result = rig["client"].wait_result(ready.shot, 120)
        assert result is not None and result.ok, (result, procs.log_tail("geometry"), procs.log_tail("renderer"))
        assert (Path(ready.shot_dir) / "bullet_time.mp4").stat().st_size > 1000
        info = json.loads((Path(ready.shot_dir) / "shot.json").read_text())
        assert sorted(info["textures_done"]) == RUN_CAMS
    finally:
        for role in workers:
            procs.stop(role)


@pytest.mark.process
def test_shot_completes_over_tls_with_authentication(rig):
    ready = shoot(rig)
    assert sorted(ready.delivered) == RUN_CAMS and ready.missing == []
    # the operator may read the store (control for the camera test below)
    assert rig["op"].fetch_store(ready.shot, "frames/cam00.jpg", 5)[:2] == b"\xff\xd8"
    out = subprocess.run(freezeframe_cmd("shoot", "--zenoh-config", str(rig["sec"].role_configs["operator"]),
                                         "--connect", rig["endpoint"]), capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stdout + out.stderr


@pytest.mark.process
def test_node_without_credentials_can_neither_publish_nor_subscribe(rig, tmp_path):
    sec, endpoint = rig["sec"], rig["endpoint"]
    ready = shoot(rig)
    shot_dir = Path(ready.shot_dir)
    good = json.loads(sec.camera_configs["cam03"].read_text())
    no_password = json.loads(json.dumps(good))
    del no_password["transport"]["auth"]
    wrong_password = json.loads(json.dumps(good))
    wrong_password["transport"]["auth"]["usrpwd"]["password"] = "guessed"
    _, other_ca = make_ca("someone else's CA")
    from cryptography.hazmat.primitives import serialization
    other_ca_pem = other_ca.public_bytes(serialization.Encoding.PEM)
    wrong_ca = json.loads(json.dumps(good))
    wrong_ca["transport"]["link"]["tls"]["root_ca_certificate_base64"] = base64.b64encode(other_ca_pem).decode()
    plain_tcp = {"mode": "client", "scouting": {"multicast": {"enabled": False}}}
    attempts = {"no password": (no_password, endpoint), "wrong password": (wrong_password, endpoint),
                "another CA": (wrong_ca, endpoint),
                "plain TCP": (plain_tcp, endpoint.replace("tls/localhost", "tcp/127.0.0.1"))}
    received = []
    for what, (config, ep) in attempts.items():
        try:
            session = open_raw(config, ep)
        except zenoh.ZError:
            continue  # refused: no session, so no publication and no subscription
        try:  # should it open, try both and let the assertions below show what got through
            session.declare_subscriber("ff/rig/shot/*/frame/*", lambda s: received.append(what))
            session.put(Keys("rig").frame(ready.shot, "cam03"), encode(a_frame(ready.shot, "cam03")), congestion_control=zenoh.CongestionControl.BLOCK)
            time.sleep(1.0)
        finally:
            session.close()
        pytest.fail(f"a node with {what} opened a session")
    # a camera shot meanwhile: the intruder would have seen its frames
    shoot(rig)
    assert received == []
    assert not (shot_dir / "frames" / "cam03.jpg").exists()


@pytest.mark.process
def test_camera_may_publish_only_under_its_own_key(rig):
    sec, endpoint = rig["sec"], rig["endpoint"]
    keys = Keys("rig")
    ready = shoot(rig)
    shot_dir = Path(ready.shot_dir)
    with Node(secure_args(sec.camera_configs["cam03"], endpoint, rig["data"], "cam03"), "camera") as cam:
        seen_frames, seen_shoots, acks = [], [], []
        cam.session.declare_subscriber(keys.frame_all, lambda s: seen_frames.append(str(s.key_expr)))
        cam.subscribe(keys.shoot, lambda m, k: seen_shoots.append(m.shot), Shoot)
        cam.subscribe(keys.ack_all_for("cam03"), lambda m, k: acks.append(m), FrameAck)
        time.sleep(0.5)
        # under another camera's key: dropped by the router, the host never sees it
        cam.session.put(keys.frame(ready.shot, "cam04"), encode(a_frame(ready.shot, "cam04")), congestion_control=zenoh.CongestionControl.BLOCK)
        # under its own key: stored (so the refusal above is the ACL, not a broken path)
        cam.session.put(keys.frame(ready.shot, "cam03"), encode(a_frame(ready.shot, "cam03")), congestion_control=zenoh.CongestionControl.BLOCK)
        assert wait_for(lambda: any(a.stored for a in acks), 10), rig["procs"].log_tail("host")
        assert (shot_dir / "frames" / "cam03.jpg").exists()
        time.sleep(0.5)
        assert not (shot_dir / "frames" / "cam04.jpg").exists()
        # it may not read the store either, nor see the other cameras' frames of the next shot
        assert cam.fetch_store(ready.shot, "frames/cam00.jpg", 2) is None
        shoot(rig)
        assert wait_for(lambda: len(seen_shoots) >= 1, 5)  # it does receive triggers (control)
        # (its own two puts come back to it locally; the real cameras' frames never do)
        assert [k for k in seen_frames if not k.endswith(("/cam03", "/cam04"))] == []
    log = (rig["procs"].log_dir / "host.log").read_text()
    assert "cam04" not in log


@pytest.mark.process
def test_the_renderers_depth_reaches_the_host_store_and_a_cameras_does_not(rig):
    """A worker's ``shot/<s>/depth/<cam>`` passes the router to the host process, which stores it
    (``nodes.host.work.store_depth``) and serves it back; the same message from a camera is refused."""
    from protocol.messages import Depth
    from viewsynth import imageio

    sec, endpoint, keys = rig["sec"], rig["endpoint"], Keys("rig")
    ready = shoot(rig)  # no renderer runs: the shot has no depth/ until one comes over the wire
    shot_dir = Path(ready.shot_dir)
    png = imageio.encode_image(np.full((48, 64), 3000, np.uint16), ".png")
    conf = imageio.encode_image(np.full((48, 64), 200, np.uint8), ".png")
    meta = {"depth_unit_m": 0.001, "conf_scale": 255, "size_wh": [64, 48], "source": "hull", "k": 0}
    with Node(secure_args(sec.role_configs["worker"], endpoint, rig["data"], "renderer-2"), "renderer") as w, \
         Node(secure_args(sec.camera_configs["cam03"], endpoint, rig["data"], "cam03"), "camera") as cam:
        time.sleep(0.5)
        cam.publish(keys.depth(ready.shot, "cam01"), Depth(ready.shot, "cam01", "cam03", png, conf, 0.001, meta))
        w.publish(keys.depth(ready.shot, "cam00"), Depth(ready.shot, "cam00", "renderer-2", png, conf, 0.001, meta))
        assert wait_for(lambda: (shot_dir / "depth" / "cam00.json").exists(), 10), rig["procs"].log_tail("host")
        assert rig["op"].fetch_store(ready.shot, "depth/cam00.png", 5) == png
        assert rig["op"].fetch_store(ready.shot, "depth/cam00_conf.png", 5) == conf
        time.sleep(0.5)
        assert not (shot_dir / "depth" / "cam01.png").exists()


@pytest.mark.process
def test_web_gateway_publishes_only_for_its_browser_cameras(rig):
    sec, endpoint = rig["sec"], rig["endpoint"]
    keys = Keys("rig")
    ready = shoot(rig)
    shot_dir = Path(ready.shot_dir)
    with Node(secure_args(sec.role_configs["web"], endpoint, rig["data"], "gw"), "web") as gw:
        acks = []
        gw.subscribe(f"{keys.root}/shot/*/ack/*", lambda m, k: acks.append(m), FrameAck)  # as nodes/web/gateway.py does
        token = gw.session.liveliness().declare_token(keys.alive("camera", "web-3"))
        time.sleep(0.5)
        assert wait_for(lambda: "web-3" in rig["op"].alive("camera"), 5)
        gw.session.put(keys.frame(ready.shot, "cam04"), encode(a_frame(ready.shot, "cam04")), congestion_control=zenoh.CongestionControl.BLOCK)
        gw.session.put(keys.frame(ready.shot, "web-3"), encode(a_frame(ready.shot, "web-3")), congestion_control=zenoh.CongestionControl.BLOCK)
        assert wait_for(lambda: any(a.cam == "web-3" and a.stored for a in acks), 10), rig["procs"].log_tail("host")
        assert (shot_dir / "frames" / "web-3.jpg").exists()
        time.sleep(0.5)
        assert not (shot_dir / "frames" / "cam04.jpg").exists()
        shoot(rig)  # the real cameras' acks of this shot are not delivered to the gateway
        time.sleep(0.5)
        assert {a.cam for a in acks} == {"web-3"}
        token.undeclare()
