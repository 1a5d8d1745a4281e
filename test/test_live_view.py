"""stack --foxglove: a Foxglove WebSocket client sees the stack's topics and their messages.

The stack serves its nodes (``--serve``, no goal) with the live view on a free port; a
plain websocket client speaks the Foxglove protocol to it: it reads the channel
advertisements, subscribes to odom and the latched map, and decodes what arrives.
"""

import json
import os
import signal
import socket
import struct
import subprocess
import sys
import time

import pytest
import websocket
from conftest import DEFAULT_MAP
from rosbags.typesys import Stores, get_typestore

# foxglove-sdk 0.30 speaks 'foxglove.sdk.v1' (it answers 400 to the older
# 'foxglove.websocket.v1'); the Foxglove app offers both.
SUBPROTOCOL = 'foxglove.sdk.v1'
STACK_TOPICS = {'/map', '/roadmap', '/plan', '/route', '/odom', '/scan', '/edge_beliefs',
                '/tf', '/tf_static', '/amcl_pose'}


def free_port():
    with socket.socket() as s:
        s.bind(('127.0.0.1', 0))
        return s.getsockname()[1]


def connect(port, deadline):
    while True:
        try:
            return websocket.create_connection(f'ws://127.0.0.1:{port}',
                                               subprotocols=[SUBPROTOCOL], timeout=2.0)
        except (ConnectionError, OSError, websocket.WebSocketException):
            if time.monotonic() > deadline:
                raise
            time.sleep(0.3)


@pytest.fixture
def live_stack():
    port = free_port()
    proc = subprocess.Popen([sys.executable, '-m', 'mdp_planner.bringup', '--serve',
                             '--foxglove', '--foxglove-port', str(port), '--timeout', '90',
                             '--map', str(DEFAULT_MAP)],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                            start_new_session=True)
    yield port
    os.killpg(proc.pid, signal.SIGINT)
    try:
        proc.wait(timeout=20)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait()


def test_client_gets_advertisements_and_messages(live_stack):
    deadline = time.monotonic() + 60
    ws = connect(live_stack, deadline)
    assert ws.getsubprotocol() == SUBPROTOCOL
    channels = {}
    info = None
    while not STACK_TOPICS <= set(channels) and time.monotonic() < deadline:
        try:
            frame = ws.recv()
        except websocket.WebSocketTimeoutException:
            continue
        if isinstance(frame, str):
            msg = json.loads(frame)
            if msg['op'] == 'serverInfo':
                info = msg
            elif msg['op'] == 'advertise':
                for c in msg['channels']:
                    channels.setdefault(c['topic'], {})[c['id']] = c
            elif msg['op'] == 'unadvertise':
                for ids in channels.values():
                    for i in msg['channelIds']:
                        ids.pop(i, None)
        channels = {topic: ids for topic, ids in channels.items() if ids}
    assert info is not None
    assert STACK_TOPICS <= set(channels), sorted(channels)
    # The stack's own TF, one channel each (no tf derived from odom beside it).
    (tf,), (tf_static,) = channels['/tf'].values(), channels['/tf_static'].values()
    assert tf['schemaName'] == tf_static['schemaName'] == 'tf2_msgs/msg/TFMessage'
    (odom,), (grid,) = channels['/odom'].values(), channels['/map'].values()
    assert odom['encoding'] == 'cdr' and odom['schemaEncoding'] == 'ros2msg'
    assert odom['schemaName'] == 'nav_msgs/msg/Odometry'
    assert 'MSG: geometry_msgs/Pose' in odom['schema']
    ws.send(json.dumps({'op': 'subscribe', 'subscriptions': [
        {'id': 1, 'channelId': odom['id']}, {'id': 2, 'channelId': grid['id']}]}))
    store = get_typestore(Stores.ROS2_JAZZY)
    got = {}
    while len(got) < 2 or len(got.get(1, [])) < 5:
        assert time.monotonic() < deadline, got.keys()
        try:
            frame = ws.recv()
        except websocket.WebSocketTimeoutException:
            continue
        if isinstance(frame, bytes) and frame[0] == 0x01:
            sub_id, _ = struct.unpack_from('<IQ', frame, 1)
            got.setdefault(sub_id, []).append(frame[13:])
    ws.close()
    pose = store.deserialize_cdr(got[1][-1], 'nav_msgs/msg/Odometry')
    # REP 105: odometry in odom, from zero where the robot stands (at (-2, -0.5) on the map).
    assert pose.header.frame_id == 'odom'
    assert pose.pose.pose.position.x == pytest.approx(0.0, abs=0.3)
    # The map is latched: it was published before this client subscribed.
    grid_msg = store.deserialize_cdr(got[2][0], 'nav_msgs/msg/OccupancyGrid')
    assert (grid_msg.info.width, grid_msg.info.height) == (384, 384)
