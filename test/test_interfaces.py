"""tf2_msgs and nav2_msgs: the official Jazzy type hashes, and usable from rclpy.

In the pip-only set-up both are generated at install time from interfaces/ by
mdp_planner/tools/build_interfaces.py (make runs it); on a distro they come from the distro.
Either way a type hash that differs from the official Jazzy one means that no tf2 or Nav2
node would match our publishers and action servers.

Where the expected hashes come from (no copy of the Jazzy debs' .json is stored where we
could read it, so each is checked against independent sources that agree with each other):

- tf2_msgs/msg/TFMessage: rmw_zenoh liveliness key expressions captured from live Jazzy
  systems (``tf2_msgs::msg::dds_::TFMessage_/RIHS01_e369d0f0...``, e.g. in the zenoh
  capture notes of several public projects), and rosbags' own RIHS01 implementation over
  its ROS2_JAZZY typestore, which :func:`test_tfmessage_hash_is_the_jazzy_typestore_one`
  recomputes here.
- nav2_msgs/action/ComputePathToPose and NavigateToPose (with every Goal / Result /
  Feedback / SendGoal / GetResult / FeedbackMessage part): the rosidl_generator_c output
  ``build/nav2_msgs/rosidl_generator_c/nav2_msgs/action/detail/*__description.c`` of two
  independent Jazzy (Ubuntu 24.04, Python 3.12) source builds of navigation2 committed to
  GitHub: Rudijs20/tb4_testing_workspace @ e65df82 and M005A/Nav2Vest @ 00f8c2f (their
  hashes are identical). Both post-date Nav2's "error_msg in every action result" change
  (navigation2 #4459, in every Jazzy release from 1.3.0), which these hashes include.
"""

import json
import subprocess
import sys
from pathlib import Path

import pytest
from conftest import ROOT, spin_until

try:
    from nav2_msgs.action import ComputePathToPose, NavigateToPose
    from tf2_msgs.msg import TFMessage
except ImportError as exc:  # say how to get them rather than a bare ImportError
    raise ImportError(f'{exc}: the set-up builds tf2_msgs and nav2_msgs; run '
                      '`.venv/bin/python mdp_planner/tools/build_interfaces.py` and read its '
                      'error') from exc

from mdp_planner.tools import build_interfaces

OFFICIAL = {
    'tf2_msgs/msg/TFMessage':
        'RIHS01_e369d0f05a23ae52508854b66f6aa0437f3449d652e8cbf22d5abe85d020f087',
    'nav2_msgs/action/ComputePathToPose':
        'RIHS01_b11d50c914791956069419b8f4ad441e3c66fcfbd9461f8e87110b77dc6febe9',
    'nav2_msgs/action/ComputePathToPose_Goal':
        'RIHS01_9b2a136db06950716ad4a46b9d01bb628703cad155650c0b8233fb6a2f2783fa',
    'nav2_msgs/action/ComputePathToPose_Result':
        'RIHS01_7178b0d4da2f4d4243f3b95db1051384e4fdd2226a14518f04547b13cdfa0253',
    'nav2_msgs/action/ComputePathToPose_Feedback':
        'RIHS01_65f211af92621424a97b9f54224f75c04e748d9b998115a39f6f03a684e01f1b',
    'nav2_msgs/action/ComputePathToPose_SendGoal':
        'RIHS01_e800806a220935f225495784663dfdd78b509335309a5127ed1112f6ce6b9dbc',
    'nav2_msgs/action/ComputePathToPose_GetResult':
        'RIHS01_386ab12c2f62a441596ef1140b3beca654a957eaac87e769c10de01b0e28208f',
    'nav2_msgs/action/ComputePathToPose_FeedbackMessage':
        'RIHS01_a086c8f040554ab5883b433bded128a1d1a732d21ca57596b7fdbe7ad2d0b64a',
    'nav2_msgs/action/NavigateToPose':
        'RIHS01_a56dba8a3234a1215e610180dc703ae25bbf406dded8b54887891c9732857eab',
    'nav2_msgs/action/NavigateToPose_Goal':
        'RIHS01_22a9dffbd6733011220460bd52edbc7843c8fc86282d40bc7ad3ca176a9dec10',
    'nav2_msgs/action/NavigateToPose_Result':
        'RIHS01_ddbff7fc6d1e51d774d5defdb8398a57cb23fa8709355002d676408bb4860b85',
    'nav2_msgs/action/NavigateToPose_Feedback':
        'RIHS01_9ebc544c7d41bd8c6060b191bf9f5e4ddca6c2f61ee9e04fcb62ed5d67218a33',
    'nav2_msgs/action/NavigateToPose_SendGoal':
        'RIHS01_a4fcb3bee1bf32e21a0e541a943b221aa0826996e2c98f079b47022b256f48b5',
    'nav2_msgs/action/NavigateToPose_GetResult':
        'RIHS01_c407920357d566771e8882b4ef4d1f1a84ee922d609920ccd57faa6d6e391dc5',
    'nav2_msgs/action/NavigateToPose_FeedbackMessage':
        'RIHS01_9d1f6fa2eb975ce733b419ac2e97b134d8ff92b6478b6559feed9a50bdfd82b3',
}


def installed_hashes(module, interface):
    """Type hashes in the installed type description ``share/<pkg>/<kind>/<name>.json``.

    The prefix is found from the Python package (``<prefix>/lib/pythonX.Y/site-packages``),
    which holds for the virtual environment and a distro alike.
    """
    prefix = Path(module.__file__).resolve().parents[4]
    package, kind, name = interface.split('/')
    path = prefix / 'share' / package / kind / f'{name}.json'
    hashes = json.loads(path.read_text())['type_hashes']
    return {h['type_name']: h['hash_string'] for h in hashes}


@pytest.mark.parametrize('interface', ['tf2_msgs/msg/TFMessage',
                                       'nav2_msgs/action/ComputePathToPose',
                                       'nav2_msgs/action/NavigateToPose'])
def test_installed_type_descriptions_carry_the_official_jazzy_hashes(interface):
    import nav2_msgs
    import tf2_msgs
    module = tf2_msgs if interface.startswith('tf2_msgs') else nav2_msgs
    got = installed_hashes(module, interface)
    expected = {name: h for name, h in OFFICIAL.items()
                if name == interface or name.startswith(interface + '_')}
    assert {name: got.get(name) for name in expected} == expected


def test_tfmessage_hash_is_the_jazzy_typestore_one():
    from rosbags.typesys import Stores, get_typestore
    store = get_typestore(Stores.ROS2_JAZZY)
    assert store.hash_rihs01('tf2_msgs/msg/TFMessage') == OFFICIAL['tf2_msgs/msg/TFMessage']


def wire_hash(node, topic):
    """The type hash that the one publisher on ``topic`` announces in discovery."""
    infos = node.get_publishers_info_by_topic(topic)
    assert len(infos) == 1, infos
    return str(infos[0].topic_type_hash)


def test_tf_message_round_trip_with_the_official_hash_on_the_wire(executor):
    import rclpy
    from geometry_msgs.msg import TransformStamped
    from rclpy.qos import QoSDurabilityPolicy, QoSProfile
    node = rclpy.create_node('interfaces_tf')
    executor.add_node(node)
    latched = QoSProfile(depth=1, durability=QoSDurabilityPolicy.TRANSIENT_LOCAL)
    got = []
    node.create_subscription(TFMessage, 'interfaces_tf_static', got.append, latched)
    pub = node.create_publisher(TFMessage, 'interfaces_tf_static', latched)
    tf = TransformStamped(child_frame_id='base_scan')
    tf.header.frame_id = 'base_link'
    tf.transform.translation.x = -0.032  # [m]
    tf.transform.rotation.w = 1.0
    pub.publish(TFMessage(transforms=[tf]))
    assert spin_until(executor, lambda: got, timeout=10.0), 'no TFMessage came back'
    back = got[0].transforms[0]
    assert (back.header.frame_id, back.child_frame_id) == ('base_link', 'base_scan')
    assert back.transform.translation.x == pytest.approx(-0.032)
    assert wire_hash(node, '/interfaces_tf_static') == OFFICIAL['tf2_msgs/msg/TFMessage']


def call_action(executor, client, goal, on_feedback=None, timeout=10.0):
    """Send ``goal`` and spin until its result; return the result response."""
    assert client.wait_for_server(timeout_sec=timeout), 'action server not discovered'
    sent = client.send_goal_async(goal, feedback_callback=on_feedback)
    assert spin_until(executor, sent.done, timeout) and sent.result().accepted
    result = sent.result().get_result_async()
    assert spin_until(executor, result.done, timeout), 'no action result'
    return result.result()


def test_compute_path_to_pose_served_and_called_in_one_process(executor):
    import rclpy
    from action_msgs.msg import GoalStatus
    from geometry_msgs.msg import PoseStamped
    from rclpy.action import ActionClient, ActionServer

    def execute(goal_handle):
        goal = goal_handle.request
        if goal.goal.pose.position.x < 0.0:  # stands in for "goal outside the map"
            goal_handle.abort()
            return ComputePathToPose.Result(error_code=ComputePathToPose.Result.GOAL_OUTSIDE_MAP,
                                            error_msg='goal outside the map')
        result = ComputePathToPose.Result(error_code=ComputePathToPose.Result.NONE)
        result.path.header.frame_id = 'map'
        result.path.poses = [goal.start, goal.goal]
        result.planning_time.nanosec = 1_000_000  # [ns]
        goal_handle.succeed()
        return result

    node = rclpy.create_node('interfaces_planner')
    executor.add_node(node)
    ActionServer(node, ComputePathToPose, 'interfaces_compute_path_to_pose', execute)
    client = ActionClient(node, ComputePathToPose, 'interfaces_compute_path_to_pose')
    goal = ComputePathToPose.Goal(planner_id='GridBased', use_start=True,
                                  start=PoseStamped(), goal=PoseStamped())
    goal.goal.header.frame_id = goal.start.header.frame_id = 'map'
    goal.goal.pose.position.x = 2.5  # [m]

    done = call_action(executor, client, goal)
    assert done.status == GoalStatus.STATUS_SUCCEEDED
    assert done.result.error_code == ComputePathToPose.Result.NONE
    assert [p.pose.position.x for p in done.result.path.poses] == [0.0, 2.5]
    assert done.result.planning_time.nanosec == 1_000_000

    goal.goal.pose.position.x = -1.0
    done = call_action(executor, client, goal)
    assert done.status == GoalStatus.STATUS_ABORTED
    assert (done.result.error_code, done.result.error_msg) == (204, 'goal outside the map')
    assert wire_hash(node, '/interfaces_compute_path_to_pose/_action/feedback') == \
        OFFICIAL['nav2_msgs/action/ComputePathToPose_FeedbackMessage']


def test_navigate_to_pose_feedback_and_result_round_trip(executor):
    import rclpy
    from action_msgs.msg import GoalStatus
    from rclpy.action import ActionClient, ActionServer

    def execute(goal_handle):
        feedback = NavigateToPose.Feedback(current_pose=goal_handle.request.pose,
                                           number_of_recoveries=1, distance_remaining=0.75)
        feedback.estimated_time_remaining.sec = 3  # [s]
        goal_handle.publish_feedback(feedback)
        goal_handle.succeed()
        return NavigateToPose.Result(error_code=NavigateToPose.Result.NONE)

    node = rclpy.create_node('interfaces_navigator')
    executor.add_node(node)
    ActionServer(node, NavigateToPose, 'interfaces_navigate_to_pose', execute)
    client = ActionClient(node, NavigateToPose, 'interfaces_navigate_to_pose')
    goal = NavigateToPose.Goal(behavior_tree='')
    goal.pose.header.frame_id = 'map'
    goal.pose.pose.position.y = 1.5  # [m]
    feedback = []
    done = call_action(executor, client, goal, lambda msg: feedback.append(msg.feedback))
    assert done.status == GoalStatus.STATUS_SUCCEEDED
    assert spin_until(executor, lambda: feedback, timeout=5.0), 'no feedback'
    assert feedback[0].current_pose.pose.position.y == pytest.approx(1.5)
    assert (feedback[0].number_of_recoveries, feedback[0].estimated_time_remaining.sec) == (1, 3)
    assert feedback[0].distance_remaining == pytest.approx(0.75)
    assert wire_hash(node, '/interfaces_navigate_to_pose/_action/feedback') == \
        OFFICIAL['nav2_msgs/action/NavigateToPose_FeedbackMessage']


def test_the_set_up_script_rebuilds_nothing_a_second_time():
    script = ROOT / 'mdp_planner' / 'tools' / 'build_interfaces.py'
    out = subprocess.run([sys.executable, str(script), '--check'], capture_output=True,
                         text=True, timeout=120)
    assert out.returncode == 0, out.stdout + out.stderr
    lines = out.stdout.strip().splitlines()
    assert len(lines) == 2, lines
    assert all(line.endswith(('up to date', 'nothing to build')) for line in lines), lines


def test_install_replaces_a_previous_install_whole(tmp_path):
    prefix, stage = tmp_path / 'prefix', tmp_path / 'stage'
    staged = build_interfaces._staged(stage, prefix)
    for rel in ['lib/libdemo_msgs.so', 'share/demo_msgs/msg/Old.json']:
        (staged / rel).parent.mkdir(parents=True, exist_ok=True)
        (staged / rel).write_text(rel)
    first = build_interfaces.install('demo_msgs', prefix, stage)
    assert (prefix / 'share/demo_msgs/msg/Old.json').is_file()
    assert build_interfaces.read_marker(prefix, 'demo_msgs')['files'] == first

    (staged / 'share/demo_msgs/msg/Old.json').unlink()
    (staged / 'share/demo_msgs/msg/New.json').write_text('new')
    build_interfaces.install('demo_msgs', prefix, stage)
    assert not (prefix / 'share/demo_msgs/msg/Old.json').exists()
    assert (prefix / 'share/demo_msgs/msg/New.json').read_text() == 'new'
    # until the installed copy imports, the marker says so and the next run rebuilds
    assert build_interfaces.read_marker(prefix, 'demo_msgs')['digest'] == 'incomplete'
