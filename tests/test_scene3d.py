"""Foxglove's 3D view of a run: the URDF the recording carries is the arm (Pinocchio reads it back as the
same model), every /tf and /scene message parses with the schema foxglove-sdk ships, the transforms are
Pinocchio's forward kinematics of the true link angles, the force arrows sit at the contact point along
the true force; and a served loop streams the same topics to a Foxglove WebSocket client."""
from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import can
import numpy as np
import pinocchio as pin
import pytest
from mcap.reader import make_reader
from netutil import free_port, wait_for_port

from arm_description import load_builtin, load_urdf_robot
from hil_sim import scenario
from hil_sim.run import run_scenario
from joint_firmware import protocol
from hil_sim.scene3d import FORCE_SCALE_M_PER_N, ROOT, TF_PERIOD_S, Scene3D, link_names, robot_urdf

EXAMPLES = Path(__file__).resolve().parent.parent / "examples"
ENV = dict(os.environ, PYTHONUNBUFFERED="1")
HIL = [sys.executable, "-m", "hil_sim.cli"]


def _decoder(schema_name: str, data: bytes):
    """A protobuf message class from the FileDescriptorSet a channel's schema carries (foxglove-sdk's own
    definition of the Foxglove schema): what Foxglove itself decodes the message with."""
    from google.protobuf import descriptor_pb2, descriptor_pool, message_factory
    pool = descriptor_pool.DescriptorPool()
    for fd in descriptor_pb2.FileDescriptorSet.FromString(data).file:
        pool.Add(fd)
    return message_factory.GetMessageClass(pool.FindMessageTypeByName(schema_name))


def _read(path: Path):
    """(topic, log time s, decoded message) of every message: JSON parsed, protobuf decoded with its schema."""
    out, classes = [], {}
    with open(path, "rb") as f:
        for schema, channel, msg in make_reader(f).iter_messages():
            if channel.message_encoding == "protobuf":
                assert schema.encoding == "protobuf" and schema.name.startswith("foxglove.")
                cls = classes.setdefault(schema.id, _decoder(schema.name, schema.data))
                m = cls.FromString(msg.data)
                assert m.SerializeToString() == msg.data  # every byte is a field of the schema
            else:
                m = json.loads(msg.data)
            out.append((channel.topic, msg.log_time * 1e-9, m))
    return out


def _se3(tr):
    return pin.SE3(pin.Quaternion(tr.rotation.w, tr.rotation.x, tr.rotation.y, tr.rotation.z).matrix(),
                   np.array([tr.translation.x, tr.translation.y, tr.translation.z]))


@pytest.mark.parametrize("name", ["lwr7", "sea1", "panda"])
def test_the_urdf_a_recording_carries_is_the_arm_pinocchio_loaded(name):
    """GIVEN a built-in arm or a URDF arm with locked joints WHEN exported THEN Pinocchio reads back the same
    kinematics, inertias and limits (RNEA and forward kinematics to 1e-12 at random states), and every
    surface primitive is drawn (a capsule as a cylinder and two spheres)."""
    if name == "panda":
        sc = scenario.load(str(EXAMPLES / "panda" / "hand_impact.toml"))
        robot = sc.robot
    else:
        robot = load_builtin(name)
    text = robot_urdf(robot)
    assert "<mesh" not in text  # nothing outside the file
    m, m2 = robot.model, pin.buildModelFromXML(text)
    d, d2 = m.createData(), m2.createData()
    assert m2.nq == m.nq and list(m2.names) == list(m.names)
    assert np.allclose(m2.lowerPositionLimit, m.lowerPositionLimit) and np.allclose(m2.upperPositionLimit, m.upperPositionLimit)
    rng = np.random.default_rng(1)
    for _ in range(20):
        q, dq, a = (rng.uniform(-1.5, 1.5, m.nq) for _ in range(3))
        assert np.allclose(pin.rnea(m, d, q, dq, a), pin.rnea(m2, d2, q, dq, a), atol=1e-12, rtol=0)
        pin.forwardKinematics(m, d, q)
        pin.forwardKinematics(m2, d2, q)
        for i in range(1, m.njoints):
            assert np.allclose(d.oMi[i].homogeneous, d2.oMi[i].homogeneous, atol=1e-12)
    import xml.etree.ElementTree as ET
    links = {el.get("name"): el for el in ET.fromstring(text).iter("link")}
    names = link_names(m)
    assert names[0] == ROOT and set(names) == set(links)
    for k, prims in enumerate(robot.surfaces):
        expected = sum(3 if p.kind == "capsule" else 1 for p in prims)
        assert len(links[names[k + 1]].findall("visual")) == expected > 0


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    out = tmp_path_factory.mktemp("scene") / "run.mcap"
    sc = scenario.load("hand_impact")
    res = run_scenario(sc, out=out)
    return sc, res, _read(out)


def test_every_transform_is_pinocchio_s_forward_kinematics_of_the_true_angles_at_100_hz(recorded):
    sc, res, msgs = recorded
    model = sc.robot.model
    data = model.createData()
    names = link_names(model)
    truth = {round(t, 6): m for topic, t, m in msgs if topic == "/sim/truth"}
    tfs = [(t, m) for topic, t, m in msgs if topic == "/tf"]
    # one every 10 ms of the run, from its first tick
    assert len(tfs) == pytest.approx(sc.duration_s / TF_PERIOD_S, abs=1.5)
    assert np.allclose(np.diff([t for t, _ in tfs]), TF_PERIOD_S, atol=1e-9)
    for t, m in tfs:
        q = np.array(truth[round(t, 6)]["q_rad"])
        pin.forwardKinematics(model, data, q)
        world = {ROOT: pin.SE3.Identity()}
        assert len(m.transforms) == model.njoints - 1
        for tr in m.transforms:  # parents come first: the chain composes in order
            assert abs(tr.timestamp.seconds + tr.timestamp.nanos * 1e-9 - t) < 1e-9
            world[tr.child_frame_id] = world[tr.parent_frame_id] * _se3(tr)
        for i in range(1, model.njoints):
            assert np.allclose(world[names[i]].homogeneous, data.oMi[i].homogeneous, atol=1e-8), (t, i)


def test_the_scene_draws_the_body_region_and_the_true_force_at_the_contact_point(recorded):
    sc, res, msgs = recorded
    model = sc.robot.model
    data = model.createData()
    (obs,) = sc.obstacles
    scenes = [(t, m) for topic, t, m in msgs if topic == "/scene"]
    # the first: the body region as a slab whose face is the body surface, labelled with its limits
    (ent,) = scenes[0][1].entities
    assert ent.id == f"obstacle/{obs.name}" and ent.frame_id == ROOT and len(ent.cubes) == 1
    cube = ent.cubes[0]
    centre = np.array([cube.pose.position.x, cube.pose.position.y, cube.pose.position.z])
    assert np.isclose((centre - obs.surface_m) @ obs.normal, -cube.size.z / 2)
    assert f"{obs.region.force_transient_N:g} N" in ent.texts[0].text
    truth = {round(t, 6): m for topic, t, m in msgs if topic == "/sim/truth"}
    arrows, released, was = 0, [], False
    tf_times = [t for topic, t, _ in msgs if topic == "/tf"]
    for t in tf_times:  # the contact's state at each drawing: the arrow goes when it stops touching
        on = truth[round(t, 6)]["contacts"][0]["in_contact"]
        if was and not on:
            released.append(t)
        was = on
    for t, m in scenes[1:]:
        tr = truth[round(t, 6)]
        (c,) = tr["contacts"]
        mine = [e for e in m.entities if e.id == f"force/{obs.name}"]
        if not c["in_contact"]:
            assert not mine
            continue
        (e,) = mine
        (a,) = e.arrows
        pin.forwardKinematics(model, data, np.array(tr["q_rad"]))
        point = data.oMi[obs.point.link].act(np.asarray(obs.point.offset_m, float))
        R = pin.Quaternion(a.pose.orientation.w, a.pose.orientation.x, a.pose.orientation.y,
                           a.pose.orientation.z).matrix()
        tail = np.array([a.pose.position.x, a.pose.position.y, a.pose.position.z])
        length = a.shaft_length + a.head_length
        f = np.array(c["force_N"])
        assert np.allclose(tail + R[:, 0] * length, point, atol=1e-6)  # the head at the contact point
        assert np.allclose(R[:, 0], f / np.linalg.norm(f), atol=1e-6)  # along the force on the arm
        assert length == pytest.approx(max(np.linalg.norm(f) * FORCE_SCALE_M_PER_N, 1e-3), rel=1e-6)
        arrows += 1
    assert arrows >= 3
    # each release (the hand bounces) deletes the arrow by its id, and nothing else does
    deleted = [t for t, m in scenes if any(d.id == f"force/{obs.name}" for d in m.deletions)]
    assert deleted == released and len(released) >= 1 and min(deleted) > res.contacts[0].onset_s


def test_the_firmware_s_identification_is_drawn_where_it_says_and_only_while_it_repeats(recorded):
    sc, res, msgs = recorded
    ident = [(t, m) for topic, t, m in msgs if topic == "/firmware/contact"]
    assert ident, "hand_impact identifies its contact"
    t_id, c = ident[0]
    est = [(t, m, e) for topic, t, m in msgs if topic == "/scene" for e in m.entities if e.id == "estimate"]
    assert est and min(t for t, _, _ in est) >= t_id
    model = sc.robot.model
    data = model.createData()
    truth = {round(t, 6): m for topic, t, m in msgs if topic == "/sim/truth"}
    t, _, e = est[0]
    pin.forwardKinematics(model, data, np.array(truth[round(t, 6)]["q_rad"]))
    point = data.oMi[c["link"]].act(np.array(c["point_m"]))
    (a,) = e.arrows
    R = pin.Quaternion(a.pose.orientation.w, a.pose.orientation.x, a.pose.orientation.y, a.pose.orientation.z).matrix()
    tail = np.array([a.pose.position.x, a.pose.position.y, a.pose.position.z])
    assert np.allclose(tail + R[:, 0] * (a.shaft_length + a.head_length), point, atol=1e-6)
    assert np.allclose(R[:, 0], np.array(c["force_N"]) / c["force_norm_N"], atol=1e-3)
    assert e.lifetime.nanos > 0  # gone by itself once the firmware stops repeating it


def test_the_recording_carries_the_urdf_once_and_body_region_limits_in_the_truth(recorded):
    sc, res, msgs = recorded
    desc = [m for topic, _, m in msgs if topic == "/robot_description"]
    assert len(desc) == 1 and desc[0]["data"] == robot_urdf(sc.robot)
    c = next(m for topic, _, m in msgs if topic == "/sim/truth")["contacts"][0]
    assert c["limit_transient_N"] == sc.obstacles[0].region.force_transient_N
    assert c["limit_quasi_static_N"] == sc.obstacles[0].region.force_qs_N


def test_the_shipped_layout_is_the_one_the_code_builds_and_names_only_recorded_topics(recorded):
    from hil_sim.foxglove_layout import layout_json
    sc, res, msgs = recorded
    path = Path(__file__).resolve().parent.parent / "docs" / "foxglove_layout.json"
    assert path.read_text() == layout_json(7) + "\n", "regenerate: python -m hil_sim.foxglove_layout > docs/foxglove_layout.json"
    recorded_topics = {topic for topic, _, _ in msgs}
    text = path.read_text()
    import re
    named = set(re.findall(r'"(/[a-z_/]+)', text))
    assert named and named <= recorded_topics, named - recorded_topics


# ---- live: a served loop, a Foxglove WebSocket client

def _ws_client(port: int, topics: set[str], seconds: float, count: int = 5):
    """Subscribe to `topics` over Foxglove's WebSocket protocol until each has `count` messages; return
    {topic: [payload bytes]} and the channels advertised."""
    from websockets.sync.client import connect
    got: dict[str, list[bytes]] = {}
    channels = {}
    with connect(f"ws://127.0.0.1:{port}", subprotocols=["foxglove.sdk.v1", "foxglove.websocket.v1"],
                 open_timeout=10, max_size=None) as ws:
        deadline = time.time() + seconds
        subscribed = {}
        while time.time() < deadline:
            try:
                msg = ws.recv(timeout=1.0)
            except TimeoutError:
                continue
            if isinstance(msg, str):
                doc = json.loads(msg)
                if doc.get("op") == "serverInfo":
                    channels["serverInfo"] = doc
                if doc.get("op") == "advertise":
                    for ch in doc["channels"]:
                        channels[ch["id"]] = ch
                        if ch["topic"] in topics and ch["id"] not in subscribed.values():
                            sid = len(subscribed) + 1
                            subscribed[ch["topic"]] = ch["id"]
                            ws.send(json.dumps({"op": "subscribe", "subscriptions": [{"id": sid, "channelId": ch["id"]}]}))
            elif msg[0] == 1:  # message data: opcode, subscription id (u32), log time (u64), payload
                sid = int.from_bytes(msg[1:5], "little")
                topic = list(subscribed)[sid - 1]
                got.setdefault(topic, []).append(bytes(msg[13:]))
            if all(len(got.get(t, [])) >= count for t in topics):
                break
    return got, channels


def test_serve_streams_joint_states_and_transforms_to_a_foxglove_websocket_client(tmp_path):
    port, ws_port = free_port(), free_port()
    proc = subprocess.Popen(HIL + ["serve", "hand_impact", "--port", str(port), "--duration", "60", "--foxglove",
                                   str(ws_port)], cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, env=ENV)
    try:
        assert wait_for_port(ws_port), proc.stderr.read() if proc.poll() is not None else "no live view"
        got, channels = _ws_client(ws_port, {"/joint_states", "/tf", "/robot_description"}, 60)
    finally:
        proc.terminate()
        _, err = proc.communicate(timeout=30)
    assert f"Foxglove live view on ws://127.0.0.1:{ws_port}" in err and "Traceback" not in err
    info = channels.pop("serverInfo")
    # a viewer can only watch: no publishing to the loop, no services, no parameters
    assert not {"clientPublish", "services", "parameters", "parametersSubscribe"} & set(info.get("capabilities", []))
    by_topic = {ch["topic"]: ch for ch in channels.values()}
    tf = by_topic["/tf"]
    assert tf["encoding"] == "protobuf" and tf["schemaName"] == "foxglove.FrameTransforms"
    import base64
    cls = _decoder("foxglove.FrameTransforms", base64.b64decode(tf["schema"]))
    frames = [cls.FromString(p) for p in got["/tf"]]
    assert len(frames) >= 5 and all(len(f.transforms) == 7 for f in frames)
    assert [tr.child_frame_id for tr in frames[0].transforms] == link_names(load_builtin("lwr7").model)[1:]
    js = [json.loads(p) for p in got["/joint_states"]]
    assert len(js) >= 5 and all(len(j["position"]) == 7 for j in js)
    assert "<robot" in json.loads(got["/robot_description"][0])["data"]  # republished for late viewers


def test_a_viewer_gets_the_per_tick_truth_at_100_hz_while_the_file_keeps_every_tick(tmp_path):
    """The live view's own context: the recording has all 200 ticks' truth, the viewer every tenth."""
    import threading

    from hil_sim.recorder import McapRecorder
    port = free_port()
    rec = McapRecorder(tmp_path / "run.mcap", 2, live=("127.0.0.1", port))
    got = {}
    viewer = threading.Thread(target=lambda: got.update(_ws_client(port, {"/sim/truth", "/firmware/state"}, 30,
                                                                   count=20)[0]))
    viewer.start()
    deadline = time.time() + 30
    while not all(rec._live_ch[t].has_sinks() for t in ("/sim/truth", "/firmware/state")):
        assert time.time() < deadline, "the viewer never subscribed"
        time.sleep(0.01)
    state = protocol.codec("TELEM_STATE")
    for k in range(200):
        rec.truth(k * 1e-3, [0.1 * k, 0.0], [], [0.0, 0.0])
        if k % 10 == 5:  # the telemetry's 100 Hz: every message
            rec.frame(can.Message(timestamp=k * 1e-3, arbitration_id=state.frame_id, is_extended_id=False,
                                  data=state.encode(dict.fromkeys(state.signal_names, 0))))
    viewer.join(30)
    rec.close()
    live = [json.loads(p)["t_s"] for p in got["/sim/truth"]]
    assert live == pytest.approx([k * 0.01 for k in range(20)], abs=1e-12)
    assert len(got["/firmware/state"]) == 20
    recorded = [m["t_s"] for topic, _, m in _read(tmp_path / "run.mcap") if topic == "/sim/truth"]
    assert recorded == pytest.approx([k * 1e-3 for k in range(200)], abs=1e-12)


def test_the_live_view_binds_loopback_by_default_and_a_bad_address_is_a_clear_error(tmp_path):
    p = subprocess.run(HIL + ["serve", "hand_impact", "--duration", "1", "--foxglove", "x:99999"], cwd=tmp_path,
                       capture_output=True, text=True, env=ENV, timeout=120)
    assert p.returncode == 3 and "--foxglove" in p.stderr and "[HOST:]PORT" in p.stderr
    assert "Traceback" not in p.stderr
    import socket
    with socket.socket() as taken:  # a port someone else listens on
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        busy = taken.getsockname()[1]
        p = subprocess.run(HIL + ["serve", "hand_impact", "--duration", "1", "--foxglove", str(busy)], cwd=tmp_path,
                           capture_output=True, text=True, env=ENV, timeout=120)
    assert p.returncode == 4 and f"the Foxglove live view cannot listen on 127.0.0.1:{busy}" in p.stderr
    assert "Address already in use" in p.stderr and "Traceback" not in p.stderr
    from hil_sim.recorder import parse_live_address
    assert parse_live_address("9000") == ("127.0.0.1", 9000)
    assert parse_live_address("0.0.0.0:9000") == ("0.0.0.0", 9000)  # another interface only when named
