"""Python Cyclone DDS peer that sees the ROS graph as `ros2 topic list` / `ros2 node list` do,
from discovery alone, on loopback only.

    names_peer.py DOMAIN SECONDS

Collects, for SECONDS after the first remote participant appears, the DDS builtin topics
(every remote publication and subscription: topic and type names) and `ros_discovery_info`
(rmw_dds_common/ParticipantEntitiesInfo: the node names and namespaces each participant
declares), then prints them as one JSON line. It then waits for one line on stdin (the test
sends it right after signalling the node), and prints a second JSON line with the seconds
until the remote participant was gone from discovery (disposed, or its lease expired), or
null after 30 s.
"""
import json
import sys
import time
from dataclasses import dataclass

DOMAIN = int(sys.argv[1])
SECONDS = float(sys.argv[2])
from ros_types import *  # noqa: E402,F401,F403  (sets the loopback-only CYCLONEDDS_URI first)

import cyclonedds.idl.annotations as annotate  # noqa: E402
from cyclonedds.builtin import (  # noqa: E402
    BuiltinDataReader,
    BuiltinTopicDcpsParticipant,
    BuiltinTopicDcpsPublication,
    BuiltinTopicDcpsSubscription,
)
from cyclonedds.core import InstanceState, Policy, Qos  # noqa: E402
from cyclonedds.domain import DomainParticipant  # noqa: E402
from cyclonedds.idl import IdlStruct  # noqa: E402
from cyclonedds.idl.types import array, sequence, uint8  # noqa: E402
from cyclonedds.sub import DataReader  # noqa: E402
from cyclonedds.topic import Topic  # noqa: E402
from cyclonedds.util import duration  # noqa: E402


# rmw_dds_common's graph messages (Iron and later: 16-byte GIDs).
@dataclass
@annotate.final
class Gid(IdlStruct, typename="rmw_dds_common::msg::dds_::Gid_"):
    data: array[uint8, 16]


@dataclass
@annotate.final
class NodeEntitiesInfo(IdlStruct, typename="rmw_dds_common::msg::dds_::NodeEntitiesInfo_"):
    node_namespace: str
    node_name: str
    reader_gid_seq: sequence[Gid]
    writer_gid_seq: sequence[Gid]


@dataclass
@annotate.final
class ParticipantEntitiesInfo(IdlStruct, typename="rmw_dds_common::msg::dds_::ParticipantEntitiesInfo_"):
    gid: Gid
    node_entities_info_seq: sequence[NodeEntitiesInfo]


dp = DomainParticipant(DOMAIN)
me = dp.guid
parts = BuiltinDataReader(dp, BuiltinTopicDcpsParticipant)
pubs = BuiltinDataReader(dp, BuiltinTopicDcpsPublication)
subs = BuiltinDataReader(dp, BuiltinTopicDcpsSubscription)
graph_qos = Qos(
    Policy.Reliability.Reliable(duration(seconds=1)),
    Policy.Durability.TransientLocal,
    Policy.History.KeepLast(1),
)
graph = DataReader(dp, Topic(dp, "ros_discovery_info", ParticipantEntitiesInfo), qos=graph_qos)

remote = {}  # participant key -> alive
endpoints = {"publications": {}, "subscriptions": {}}
nodes = {}


def poll():
    # A disposed or unregistered instance may come as an invalid sample (no data): use what it
    # carries (the key of builtin topics) and skip the rest.
    for s in parts.take(N=100):
        key = getattr(s, "key", None)
        if key is not None and key != me:
            remote[key] = s.sample_info.instance_state == InstanceState.Alive
    for kind, rd in (("publications", pubs), ("subscriptions", subs)):
        for s in rd.take(N=500):
            key = getattr(s, "key", None)
            if key is None:
                continue
            if s.sample_info.instance_state != InstanceState.Alive:
                endpoints[kind].pop(str(key), None)
            elif s.participant_key != me:
                endpoints[kind][str(key)] = {"topic": s.topic_name, "type": s.type_name}
    for s in graph.take(N=100):
        for n in getattr(s, "node_entities_info_seq", []):
            nodes[(n.node_namespace, n.node_name)] = True


t0 = time.time()
while not remote and time.time() - t0 < 60:
    poll()
    time.sleep(0.05)
if not remote:
    sys.exit(f"no remote participant on domain {DOMAIN} within 60 s")
t1 = time.time()
while time.time() - t1 < SECONDS:
    poll()
    time.sleep(0.05)
print(
    json.dumps(
        {
            "publications": sorted(endpoints["publications"].values(), key=lambda e: e["topic"]),
            "subscriptions": sorted(endpoints["subscriptions"].values(), key=lambda e: e["topic"]),
            "nodes": [{"namespace": ns, "name": n} for ns, n in sorted(nodes)],
        }
    ),
    flush=True,
)
sys.stdin.readline()
t2 = time.time()
left = None
while time.time() - t2 < 30:
    poll()
    # Gone: the participant disposed (or expired), or at least all of its endpoints.
    if not any(remote.values()) or not (endpoints["publications"] or endpoints["subscriptions"]):
        left = time.time() - t2
        break
    time.sleep(0.01)
print(json.dumps({"left_after": left, "participant_gone": not any(remote.values())}), flush=True)
