"""The rig's ROS graph without its work: the in-run baseline of `ctsdr bench --rig`.

Each node of the sim profile is mirrored by a *skeleton*: a plain rclpy `Node` on a
`SingleThreadedExecutor`, with the real node's subscriptions, publishers, services,
clients and periodic jobs (stock `create_subscription`, `create_publisher`,
`create_timer`, callbacks that do nothing), publishing pre-serialized messages of the real
sizes at the real rates. A skeleton process costs what the executor and DDS alone cost
for this graph; `ctsdr bench --rig` prints each node's CPU beside its skeleton's.

The spec is read from the nodes' source (ctsdr_*/*_node.py, ctsdr_tools/sim_arm.py,
ctsdr_drive/drive_node.py, ctsdr_bag/recorder_node.py) and its rates and sizes from their
parameter files (config/*.yaml), per phase:

- `rest`: `ctsdr bringup sim` with nothing commanded: the stage is not homed, so
  shape_node publishes `shape_fiber` only; drive_node polls at `idle_status_rate_hz`,
  sim_arm ticks at `idle_rate_hz`, the supervisor checks at its disarmed period;
  the recorder is idle but subscribed to every listed topic that has a publisher.
- `trial`: a sim_short trial: shape_node also publishes `shape`, `tip`, `tip_error` and
  `shape_error`, shape_world `shape_world` and `tip_world`, drive_node's joint_states run
  at `status_rate_hz`, the supervisor checks at `check_period_s` (armed), the trial
  runner subscribes to sim_arm's `tool_state` (which it then publishes), and the recorder
  has its parameter clients.

What a skeleton leaves out on purpose: the work (TCP, serial, reconstruction, the bag's
disk writes) and the nodes' own threads (`SubscriptionServer`): the baseline is stock
rclpy. sim_stage is no ROS node and has none.

    python -m ctsdr_tools.bench_skeleton SPEC_JSON     # one skeleton process (the bench
                                                       # starts them; SIGINT ends it)
"""
from __future__ import annotations

import importlib
import json
import sys
from pathlib import Path
from typing import Any, Mapping, NamedTuple

from ctsdr_tools.bringup import profile_nodes

PHASES = ('rest', 'trial')
SKELETON_MODULE = 'ctsdr_tools.bench_skeleton'


class Qos(NamedTuple):
    reliable: bool = True
    latched: bool = False        # transient local
    depth: int = 10


RELIABLE = Qos()
SENSOR = Qos(reliable=False, depth=5)            # rclpy's qos_profile_sensor_data
LATCHED = Qos(latched=True, depth=1)
EVENTS = Qos(latched=True, depth=100)            # /trial_events, supervisor/events


class Payload(NamedTuple):
    """What a skeleton publishes: `kind` of message and its size (gauges, poses, ...)."""

    kind: str          # strain | path | pose | float64 | joint_state | diagnostics | string | bool
    size: int = 0      # gauges, poses, joints, key-value pairs, characters
    frame_id: str = ''


class Pub(NamedTuple):
    topic: str
    msg_type: str      # 'sensor_msgs/msg/PointCloud2'
    qos: Qos
    rate_hz: float     # > 0: periodic; 0: made, never published (unless `once`)
    payload: Payload
    once: bool = False  # published once at start (latched state, a plan)


class Sub(NamedTuple):
    topic: str
    msg_type: str
    qos: Qos


class Endpoint(NamedTuple):
    """A service or a client."""

    name: str
    srv_type: str      # 'std_srvs/srv/Trigger'


class Job(NamedTuple):
    """A periodic job that publishes nothing itself (an interlock check, a discovery tick)."""

    what: str
    period_s: float


class NodeSkeleton(NamedTuple):
    name: str
    publishers: tuple[Pub, ...] = ()
    subscriptions: tuple[Sub, ...] = ()
    jobs: tuple[Job, ...] = ()
    services: tuple[Endpoint, ...] = ()
    clients: tuple[Endpoint, ...] = ()
    parameter_services: bool = True     # rclpy's six, as every node has (not the bringup's)


class SkeletonError(ValueError):
    """A skeleton spec could not be built or read (what was wrong, with the value)."""


# -- the spec -----------------------------------------------------------------------------

POINTCLOUD2 = 'sensor_msgs/msg/PointCloud2'
JOINT_STATE = 'sensor_msgs/msg/JointState'
PATH = 'nav_msgs/msg/Path'
POSE = 'geometry_msgs/msg/PoseStamped'
FLOAT64 = 'std_msgs/msg/Float64'
STRING = 'std_msgs/msg/String'
BOOL = 'std_msgs/msg/Bool'
DIAGNOSTICS = 'diagnostic_msgs/msg/DiagnosticArray'
TRIGGER = 'std_srvs/srv/Trigger'
SET_BOOL = 'std_srvs/srv/SetBool'
PARAMETER_SERVICES = (('describe_parameters', 'rcl_interfaces/srv/DescribeParameters'),
                      ('get_parameters', 'rcl_interfaces/srv/GetParameters'),
                      ('get_parameter_types', 'rcl_interfaces/srv/GetParameterTypes'),
                      ('list_parameters', 'rcl_interfaces/srv/ListParameters'),
                      ('set_parameters', 'rcl_interfaces/srv/SetParameters'),
                      ('set_parameters_atomically', 'rcl_interfaces/srv/SetParametersAtomically'))
# key-value pairs in each node's /diagnostics status (counted in its _publish_diagnostics)
DIAGNOSTIC_VALUES = {'mock_odisi': 12, 'odisi_node': 45, 'shape_node': 20, 'shape_world': 12,
                     'sim_arm': 0, 'supervisor': 25, 'bag_recorder': 15, 'drive_node': 30}
METADATA_CHARS = 600            # odisi_node ~/metadata: the instrument's metadata JSON
JOINTS = 2                      # drive_node: insertion + drill (the drill alone while unhomed)


class RigParameters(NamedTuple):
    """What the skeletons take from config/*.yaml (`rig_parameters`)."""

    params: Mapping[str, Mapping[str, Any]]     # node -> ros__parameters

    def get(self, node: str, name: str, default: Any) -> Any:
        return self.params.get(node, {}).get(name, default)

    def rate_hz(self, node: str, name: str, default: float) -> float:
        return float(self.get(node, name, default))

    def period_hz(self, node: str, name: str, default_s: float) -> float:
        period = float(self.get(node, name, default_s))
        if not period > 0.0:
            raise SkeletonError(f'{node}.{name} = {period!r}: expected a period > 0 s')
        return 1.0 / period


def rig_parameters(config: Path | None = None) -> RigParameters:
    """The sim profile's parameter files (bringup's own reader and checks)."""
    from ctsdr_tools.bringup import config_dir, load_params_file, profile_nodes
    folder = config or config_dir()
    return RigParameters({spec.name: load_params_file(folder / f'{spec.name}.yaml', spec.name)
                          for spec in profile_nodes('sim') if spec.ros})


def _topic(name: str) -> str:
    return name if name.startswith('/') else f'/{name}'


def _diag(rig: RigParameters, node: str, default_s: float = 1.0) -> Pub:
    return Pub('/diagnostics', DIAGNOSTICS, RELIABLE,
               rig.period_hz(node, 'diagnostics_period_s', default_s),
               Payload('diagnostics', DIAGNOSTIC_VALUES[node]))


def fiber_poses(rig: RigParameters) -> int:
    """Poses of shape_node's fiber view: one per gauge in [base_s_m, base_s_m + length_m]."""
    pitch = float(rig.get('mock_odisi', 'gauge_pitch_m', 0.00065))
    length = float(rig.get('shape_node', 'length_m', 0.045))
    if not pitch > 0.0:
        raise SkeletonError(f'mock_odisi.gauge_pitch_m = {pitch!r}: expected > 0 m')
    return int(round(length / pitch)) + 1


class TrialDuty(NamedTuple):
    """How much of a trial the arm moves and the tube is out (`trial_duty`)."""

    arm_moving: float = 0.0       # share of the trial's time
    deployed: float = 0.0         # share with the stage out (a deployed shape, its errors)
    mean_deployed_m: float = 0.0  # time-weighted deployed length


def trial_duty(protocol: Any, time_scale: float = 1.0) -> TrialDuty:
    """The shares of a trial's time from its step plan (ctsdr_tools.trial.plan_steps):
    each step is its move (distance / speed) and its recording (`record_s`), both divided
    by the time scale; drill ramps and waits are left out (a few tenths of a second per
    step), so the shares are a little high."""
    from ctsdr_tools.trial import plan_steps
    speed = protocol.speed_mps * time_scale
    record = protocol.record_s / time_scale
    total = arm = deployed = deployed_m_s = 0.0
    arm_m = stage_m = 0.0
    for step in plan_steps(protocol):
        move = (abs(step.arm_m - arm_m) + abs(step.stage_m - stage_m)) / speed
        total += move + record
        if step.actuator == 'arm':
            arm += move
        if stage_m > 0 or step.stage_m > 0:       # out while moving from or to a position > 0
            deployed += move
            deployed_m_s += move * (stage_m + step.stage_m) / 2
        if step.stage_m > 0:
            deployed += record
            deployed_m_s += record * step.stage_m
        arm_m, stage_m = step.arm_m, step.stage_m
    if not total > 0:
        return TrialDuty()
    return TrialDuty(arm / total, deployed / total, deployed_m_s / total)


AT_REST = TrialDuty()


def rig_skeletons(rig: RigParameters, phase: str, duty: TrialDuty = AT_REST) -> list[NodeSkeleton]:
    """The sim profile's ROS nodes as skeletons (start order, sim_stage left out).

    `duty` (trial phase): sim_arm ticks at `rate_hz` while the arm moves and at
    `idle_rate_hz` otherwise; the errors follow the deployed share; the deployed shape
    (and shape_world's) has the poses of the mean deployed length."""
    if phase not in PHASES:
        raise SkeletonError(f'phase {phase!r}: expected one of {PHASES}')
    trial = phase == 'trial'
    strain_hz = rig.rate_hz('mock_odisi', 'rate_hz', 31.25)
    gauges = int(rig.get('mock_odisi', 'gauge_count', 1000))
    pitch = float(rig.get('mock_odisi', 'gauge_pitch_m', 0.00065))
    in_trial = strain_hz if trial else 0.0        # the deployed shape needs a homed stage
    drive_hz = (rig.rate_hz('drive_node', 'status_rate_hz', 50.0) if trial else
                min(rig.rate_hz('drive_node', 'idle_status_rate_hz', 10.0),
                    rig.rate_hz('drive_node', 'status_rate_hz', 50.0)))
    # one device line per status reply and per heartbeat's answer
    raw_hz = drive_hz + rig.period_hz('drive_node', 'heartbeat_period_s', 0.1)
    arm_moving_hz = rig.rate_hz('sim_arm', 'rate_hz', 50.0)
    arm_idle_hz = min(rig.rate_hz('sim_arm', 'idle_rate_hz', 20.0), arm_moving_hz)
    arm_hz = arm_idle_hz + (duty.arm_moving * (arm_moving_hz - arm_idle_hz) if trial else 0.0)
    errors_hz = in_trial * duty.deployed
    check_s = float(rig.get('supervisor', 'check_period_s', 0.02))
    # armed (check_period_s) while the drill spins or the stage moves: all of a trial but
    # the recordings' tails (disarm_delay_s); disarmed at rest
    check_period_s = check_s if trial else min(10.0 * check_s, 0.2)
    strain = Payload('strain', gauges, str(rig.get('odisi_node', 'frame_id', 'ctsdr_fiber')))
    fiber = Payload('path', fiber_poses(rig),
                    str(rig.get('shape_node', 'fiber_frame_id', 'ctsdr_fiber_base')))
    base = str(rig.get('shape_node', 'frame_id', 'ctsdr_base'))
    poses = 1 + int(round(duty.mean_deployed_m / pitch))        # the exit, then the gauges out
    shape, tip = Payload('path', poses, base), Payload('pose', 0, base)
    world = str(rig.get('sim_arm', 'world_frame', 'world'))
    state = Payload('string', 12)

    nodes = [
        NodeSkeleton('mock_odisi', publishers=(_diag(rig, 'mock_odisi'),),
                     subscriptions=(Sub('/joint_states', JOINT_STATE, SENSOR),)),
        NodeSkeleton('odisi_node', publishers=(
            Pub('/strain', POINTCLOUD2, Qos(depth=int(rig.get('odisi_node', 'strain_qos_depth', 500))),
                strain_hz, strain),
            Pub('/tare', POINTCLOUD2, LATCHED, 0.0, strain, once=True),
            # on a change of the instrument's metadata only (OdisiSession)
            Pub('/odisi_node/metadata', STRING, LATCHED, 0.0, Payload('string', METADATA_CHARS),
                once=True),
            Pub('/odisi_node/state', STRING, LATCHED, 0.0, state, once=True),
            _diag(rig, 'odisi_node'))),
        NodeSkeleton('shape_node', publishers=(
            Pub('/shape', PATH, RELIABLE, in_trial, shape),
            Pub('/shape_fiber', PATH, RELIABLE, strain_hz, fiber),
            Pub('/tip', POSE, RELIABLE, in_trial, tip),
            Pub('/shape_markers', 'visualization_msgs/msg/MarkerArray', RELIABLE, 0.0,
                Payload('none')),
            Pub('/planned_shape', PATH, LATCHED, 0.0, Payload('path', 200, base), once=trial),
            Pub('/tip_error', FLOAT64, RELIABLE, errors_hz, Payload('float64')),
            Pub('/shape_error', FLOAT64, RELIABLE, errors_hz, Payload('float64')),
            _diag(rig, 'shape_node')),
            subscriptions=(Sub('/strain', POINTCLOUD2, Qos(depth=500)),
                           Sub('/joint_states', JOINT_STATE, SENSOR)),
            services=(Endpoint('/shape_node/reload_calibration', TRIGGER),)),
        NodeSkeleton('shape_world', publishers=(
            Pub('/shape_world', PATH, RELIABLE, in_trial, shape._replace(frame_id=world)),
            Pub('/tip_world', POSE, RELIABLE, in_trial, tip._replace(frame_id=world)),
            _diag(rig, 'shape_world')),
            subscriptions=(Sub('/arm_pose', POSE, RELIABLE), Sub('/shape', PATH, RELIABLE),
                           Sub('/tip', POSE, RELIABLE))),
        NodeSkeleton('sim_arm', publishers=(
            Pub('/arm_pose', POSE, RELIABLE, arm_hz, Payload('pose', 0, world)),
            # published only while someone subscribes: the trial runner
            Pub('/sim_arm/tool_state', JOINT_STATE, RELIABLE, arm_hz if trial else 0.0,
                Payload('joint_state', 1)),
            Pub('/sim_arm/state', STRING, LATCHED, 0.0, Payload('string', 120), once=True)),
            subscriptions=(Sub('/sim_arm/tool_command', JOINT_STATE, RELIABLE),),
            services=(Endpoint('/sim_arm/stop', TRIGGER), Endpoint('/sim_arm/zero', TRIGGER))),
        NodeSkeleton('supervisor', publishers=(
            Pub('/supervisor/tripped', BOOL, LATCHED, 0.0, Payload('bool'), once=True),
            Pub('/supervisor/state', STRING, LATCHED, 0.0, state, once=True),
            Pub('/supervisor/events', STRING, EVENTS, 0.0, Payload('string', 200)),
            _diag(rig, 'supervisor')),
            subscriptions=(Sub('/shape', PATH, Qos(depth=100)), Sub('/strain', POINTCLOUD2, SENSOR),
                           Sub('/tip_error', FLOAT64, RELIABLE),
                           Sub('/odisi_node/state', STRING, LATCHED),
                           Sub('/joint_states', JOINT_STATE, SENSOR)),
            jobs=(Job('interlock check', check_period_s),),
            services=(Endpoint('/supervisor/reset', TRIGGER),),
            clients=(Endpoint('/drive_node/stop', TRIGGER), Endpoint('/drive_node/estop', TRIGGER))),
        NodeSkeleton('drive_node', publishers=(
            Pub('/joint_states', JOINT_STATE, RELIABLE, drive_hz, Payload('joint_state', JOINTS)),
            Pub('/diagnostics', DIAGNOSTICS, RELIABLE, 1.0,
                Payload('diagnostics', DIAGNOSTIC_VALUES['drive_node'])),
            Pub('/drive_node/state', STRING, RELIABLE, 0.0, state, once=True),
            Pub('/drive_node/raw_rx', STRING, SENSOR, raw_hz, Payload('string', 60))),
            subscriptions=(Sub('/drive_node/joint_command', JOINT_STATE, RELIABLE),
                           Sub('/drive_node/insertion_position_cmd', FLOAT64, RELIABLE)),
            services=tuple(Endpoint(f'/drive_node/{name}', TRIGGER) for name in (
                'stop', 'estop', 'reset', 'home', 'zero', 'step_forward', 'step_backward'))
            + (Endpoint('/drive_node/drill', SET_BOOL), Endpoint('/drive_node/hold', SET_BOOL))),
    ]
    nodes.append(_recorder(rig, nodes, trial))
    order = [spec.name for spec in profile_nodes('sim')]
    return sorted(nodes, key=lambda node: order.index(node.name))


def _recorder(rig: RigParameters, nodes: list[NodeSkeleton], trial: bool) -> NodeSkeleton:
    """bag_recorder: subscribed to every listed topic that has a publisher, with the
    publishers' own reliability and durability at `subscription_depth`; at rest (idle) to
    the transient-local ones only (its latched topics and event logs: docs/bags.md)."""
    depth = int(rig.get('bag_recorder', 'subscription_depth', 100))
    offered: dict[str, list[Pub]] = {}
    for node in nodes:
        for pub in node.publishers:
            offered.setdefault(pub.topic, []).append(pub)
    offered.setdefault('/trial_events', []).append(
        Pub('/trial_events', STRING, EVENTS, 0.0, Payload('string')))
    subs = []
    for topic in dict.fromkeys(_topic(t) for t in rig.get('bag_recorder', 'topics', [])):
        pubs = offered.get(topic)
        if not pubs:
            continue            # nothing publishes it in the sim profile (odisi_node/raw)
        latched = all(p.qos.latched for p in pubs)
        if not trial and not latched:
            continue            # a stream: no subscription while idle
        subs.append(Sub(topic, pubs[0].msg_type,
                        Qos(reliable=all(p.qos.reliable for p in pubs),
                            latched=latched, depth=depth)))
    clients: tuple[Endpoint, ...] = ()
    if trial:        # AsyncParameterClient per parameter node, made once a bag is open
        # '*': every node on the graph, i.e. the sim profile's ROS nodes
        listed: list[str] = list(rig.get('bag_recorder', 'parameter_nodes', []))
        asked = ([spec.name for spec in profile_nodes('sim') if spec.ros] if '*' in listed
                 else listed)
        clients = tuple(Endpoint(f'/{name}/{service}', srv)
                        for name in asked for service, srv in PARAMETER_SERVICES)
    return NodeSkeleton(
        'bag_recorder', publishers=(_diag(rig, 'bag_recorder'),), subscriptions=tuple(subs),
        jobs=(Job('discovery', float(rig.get('bag_recorder', 'discovery_period_s', 0.5))),),
        services=tuple(Endpoint(f'/bag_recorder/{name}', TRIGGER)
                       for name in ('start', 'stop', 'split')),
        clients=clients)


def runner_skeleton(phase: str) -> NodeSkeleton:
    """The process beside the nodes: `ctsdr bringup`'s node at rest (its two drive-stop
    clients), the trial runner's in a trial (RigClient, RosTrialRig and the bringup's
    node; they are three nodes in two contexts there, one node here)."""
    stops = (Endpoint('/drive_node/stop', TRIGGER), Endpoint('/drive_node/estop', TRIGGER))
    if phase == 'rest':
        return NodeSkeleton('ctsdr_bringup', clients=stops, parameter_services=False)
    if phase != 'trial':
        raise SkeletonError(f'phase {phase!r}: expected one of {PHASES}')
    deep = Qos(depth=100)
    return NodeSkeleton(
        'ctsdr_trial',
        publishers=(Pub('/trial_events', STRING, EVENTS, 0.0, Payload('string', 300)),
                    Pub('/drive_node/joint_command', JOINT_STATE, deep, 0.0, Payload('joint_state', 1)),
                    Pub('/sim_arm/tool_command', JOINT_STATE, RELIABLE, 0.0, Payload('joint_state', 1))),
        subscriptions=(Sub('/joint_states', JOINT_STATE, deep), Sub('/diagnostics', DIAGNOSTICS, deep),
                       Sub('/shape', PATH, deep), Sub('/tip_error', FLOAT64, deep),
                       Sub('/shape_error', FLOAT64, deep),
                       Sub('/sim_arm/tool_state', JOINT_STATE, RELIABLE),
                       Sub('/sim_arm/state', STRING, LATCHED),
                       Sub('/supervisor/tripped', BOOL, LATCHED),
                       Sub('/supervisor/events', STRING, EVENTS)),
        clients=stops + tuple(Endpoint(name, srv) for name, srv in (
            ('/bag_recorder/set_parameters', 'rcl_interfaces/srv/SetParameters'),
            ('/shape_node/set_parameters', 'rcl_interfaces/srv/SetParameters'),
            ('/bag_recorder/start', TRIGGER), ('/bag_recorder/stop', TRIGGER),
            ('/supervisor/reset', TRIGGER), ('/sim_arm/stop', TRIGGER),
            ('/drive_node/zero', TRIGGER), ('/drive_node/reset', TRIGGER),
            ('/drive_node/home', TRIGGER), ('/drive_node/drill', SET_BOOL))))


def published_rates(nodes: list[NodeSkeleton]) -> dict[str, float]:
    """Topic -> messages per second the skeletons publish on it (all publishers)."""
    out: dict[str, float] = {}
    for node in nodes:
        for pub in node.publishers:
            out[pub.topic] = out.get(pub.topic, 0.0) + pub.rate_hz
    return out


# -- JSON (the bench hands each process its spec) ------------------------------------------

def to_json(node: NodeSkeleton) -> str:
    return json.dumps(node)      # NamedTuples are tuples: lists in JSON, rebuilt by from_json


def from_json(text: str) -> NodeSkeleton:
    try:
        name, pubs, subs, jobs, services, clients, parameter_services = json.loads(text)
        return NodeSkeleton(
            name,
            tuple(Pub(t, m, Qos(*q), float(r), Payload(*p), bool(o)) for t, m, q, r, p, o in pubs),
            tuple(Sub(t, m, Qos(*q)) for t, m, q in subs),
            tuple(Job(w, float(p)) for w, p in jobs),
            tuple(Endpoint(*e) for e in services), tuple(Endpoint(*e) for e in clients),
            bool(parameter_services))
    except (ValueError, TypeError) as exc:
        raise SkeletonError(f'not a skeleton spec: {exc}') from None


# -- the skeleton process (rclpy from here on) ----------------------------------------------

def _interface(name: str) -> Any:
    """'sensor_msgs/msg/PointCloud2' -> the class."""
    package, kind, cls = name.split('/')
    return getattr(importlib.import_module(f'{package}.{kind}'), cls)


def payload_message(payload: Payload, msg_type: str) -> Any:
    """A message of the real size (content does not matter: nobody reads it)."""
    cls = _interface(msg_type)
    kind, n, frame_id = payload
    if kind == 'strain':
        from sensor_msgs.msg import PointField
        fields = [PointField(name=name, offset=4 * i, datatype=PointField.FLOAT32, count=1)
                  for i, name in enumerate(('s', 'strain', 'quality'))]
        msg = cls(height=1, width=n, fields=fields, point_step=12, row_step=12 * n,
                  is_dense=True, data=bytes(12 * n))
        msg.header.frame_id = frame_id
        return msg
    if kind == 'path':
        from geometry_msgs.msg import PoseStamped
        msg = cls(poses=[PoseStamped() for _ in range(n)])
        msg.header.frame_id = frame_id
        for pose in msg.poses:
            pose.header.frame_id = frame_id
        return msg
    if kind == 'pose':
        msg = cls()
        msg.header.frame_id = frame_id
        return msg
    if kind == 'joint_state':
        return cls(name=[f'ctsdr_joint_{i}' for i in range(n)], position=[0.0] * n,
                   velocity=[0.0] * n)
    if kind == 'diagnostics':
        from diagnostic_msgs.msg import DiagnosticStatus, KeyValue
        return cls(status=[DiagnosticStatus(
            name='node: what it reports', message='OK', hardware_id='hardware id',
            values=[KeyValue(key=f'key number {i:3d}', value='12.345') for i in range(n)])])
    if kind == 'string':
        return cls(data='x' * n)
    return cls()


def payload_bytes(payload: Payload, msg_type: str) -> bytes:
    from rclpy.serialization import serialize_message
    return serialize_message(payload_message(payload, msg_type))


def _qos(q: Qos):
    from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
    return QoSProfile(depth=q.depth,
                      reliability=ReliabilityPolicy.RELIABLE if q.reliable else ReliabilityPolicy.BEST_EFFORT,
                      durability=DurabilityPolicy.TRANSIENT_LOCAL if q.latched else DurabilityPolicy.VOLATILE)


def run_skeleton(spec: NodeSkeleton, ready: Path | None = None) -> int:
    """Build the node of `spec`, spin it until SIGINT/SIGTERM; touch `ready` once built."""
    import rclpy
    from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
    from rclpy.node import Node

    rclpy.init()
    node = Node(spec.name, start_parameter_services=spec.parameter_services)
    for sub in spec.subscriptions:
        node.create_subscription(_interface(sub.msg_type), sub.topic, lambda _msg: None,
                                 _qos(sub.qos), raw=True)
    for pub in spec.publishers:
        publisher = node.create_publisher(_interface(pub.msg_type), pub.topic, _qos(pub.qos))
        if pub.rate_hz <= 0.0 and not pub.once:
            continue
        data = payload_bytes(pub.payload, pub.msg_type)
        if pub.once:
            publisher.publish(data)
        if pub.rate_hz > 0.0:
            node.create_timer(1.0 / pub.rate_hz,
                              lambda publisher=publisher, data=data: publisher.publish(data))
    for job in spec.jobs:
        node.create_timer(job.period_s, lambda: None)
    for service in spec.services:
        node.create_service(_interface(service.srv_type), service.name,
                            lambda _request, response: response)
    for client in spec.clients:
        node.create_client(_interface(client.srv_type), client.name)
    executor = SingleThreadedExecutor()
    executor.add_node(node)
    if ready is not None:
        ready.touch()
    try:
        executor.spin()       # rclpy's own SIGINT/SIGTERM handlers end it
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        executor.shutdown()
        node.destroy_node()
        rclpy.try_shutdown()
    return 0


def main(argv: list[str] | None = None) -> int:
    args = list(sys.argv[1:] if argv is None else argv)
    if len(args) not in (1, 2):
        print('usage: python -m ctsdr_tools.bench_skeleton SPEC_JSON [READY_FILE]',
              file=sys.stderr)
        return 2
    try:
        spec = from_json(args[0])
    except SkeletonError as exc:
        print(f'bench_skeleton: {exc}', file=sys.stderr)
        return 2
    return run_skeleton(spec, Path(args[1]) if len(args) == 2 else None)


if __name__ == '__main__':
    raise SystemExit(main())
