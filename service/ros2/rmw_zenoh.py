"""rmw_zenoh's wire conventions as pure functions: key expressions, liveliness tokens,
QoS strings, entity GIDs and the per-sample attachment. No I/O: the caller owns the Zenoh
session and passes its id in.

What ROS 2 (Jazzy and later, ``rmw_zenoh_cpp`` on zenoh 1.x) expects, from ros2/rmw_zenoh's
``docs/design.md`` and the source it points to (``rmw_zenoh_cpp/src/detail/``):

- data key (design.md "Topic and Service name mapping to Zenoh key expressions";
  ``liveliness_utils.cpp`` ``TopicInfo::TopicInfo``)::

      <domain_id>/<fully qualified name, leading and trailing '/' stripped>/<DDS type name>/<type hash>
      0/robot1/chatter/std_msgs::msg::dds_::String_/RIHS01_df66...1a18

- DDS type name (``type_support_common.hpp`` ``_create_type_name``):
  ``<package>::msg::dds_::<Name>_``.
- liveliness tokens (design.md "Graph Cache"; ``liveliness_utils.cpp`` ``Entity::Entity``)::

      @ros2_lv/<domain>/<zid>/<node id>/<node id>/NN/<enclave>/<namespace>/<node name>
      @ros2_lv/<domain>/<zid>/<node id>/<entity id>/MP/<enclave>/<namespace>/<node name>/
          <topic>/<type name>/<type hash>/<qos>

  every name part "mangled" (each '/' replaced by '%'; ``mangle_name``), so an empty
  namespace or the default enclave ``/`` is ``%``; ``<zid>`` is the session's Zenoh id as
  Zenoh prints it (``zenoh::Id::to_string``, the same Rust ``Display`` as Python's
  ``str(session.info.zid())``).
- QoS string (``liveliness_utils.cpp`` ``qos_to_keyexpr``)::

      <reliability>:<durability>:<history>,<depth>:<deadline s>,<ns>:<lifespan s>,<ns>:
          <liveliness>,<lease s>,<lease ns>

  each field empty when it equals rmw_zenoh's default (``qos.cpp``: RELIABLE, VOLATILE,
  KEEP_LAST, depth 42, infinite durations, AUTOMATIC), else the rmw enum number (``rmw/types.h``).
  The profile written is the one after ``QoS::best_available_qos`` (system defaults and depth 0
  replaced by those defaults), so ``rclcpp``'s talker (RELIABLE, VOLATILE, KEEP_LAST 7) is
  ``::,7:,:,:,,``.
- GID (``liveliness_utils.cpp`` ``Entity::Entity``): XXH3-128 (seed 0) of the entity's whole
  liveliness key, ``low64`` then ``high64``, each little-endian: 16 bytes.
- attachment (design.md "Publishers"; ``attachment_helpers.cpp``
  ``AttachmentData::serialize_to_zbytes``, zenoh-ext serializer): sequence number int64 LE
  (per publisher, from 1: ``rmw_publisher_data.cpp``), source timestamp int64 LE (ns since
  the UNIX epoch), the GID as a zenoh-ext sequence (LEB128 length, 0x10, then 16 bytes):
  33 bytes. A subscriber drops a sample without one (``rmw_subscription_data.cpp``: "Unable
  to obtain attachment") and counts a sequence step other than +1 per GID as lost messages,
  so each publisher numbers its own puts 1, 2, 3, ...
"""

from __future__ import annotations

import re
import struct
from dataclasses import dataclass
from enum import IntEnum, StrEnum

import xxhash

#: The hermetic prefix of every rmw_zenoh liveliness token (``ADMIN_SPACE``).
ADMIN_SPACE = "@ros2_lv"
#: What each '/' of a name becomes in a liveliness token (``SLASH_REPLACEMENT``).
SLASH_REPLACEMENT = "%"
#: ``RMW_GID_STORAGE_SIZE``: bytes of an entity GID.
GID_SIZE = 16
#: ``RMW_DURATION_INFINITE`` as (seconds, nanoseconds).
DURATION_INFINITE = (9223372036, 854775807)
#: ``RMW_QOS_*_DEFAULT`` durations ("unspecified"): (0, 0).
DURATION_UNSPECIFIED = (0, 0)
#: The depth rmw_zenoh substitutes for a depth of 0 (``RMW_ZENOH_DEFAULT_HISTORY_DEPTH``).
DEFAULT_DEPTH = 42


class EntityKind(StrEnum):
    """The entity kind chunk of a liveliness token."""

    NODE = "NN"
    PUBLISHER = "MP"
    SUBSCRIPTION = "MS"
    SERVICE = "SS"
    CLIENT = "SC"


class Reliability(IntEnum):
    """``rmw_qos_reliability_policy_e``."""

    SYSTEM_DEFAULT = 0
    RELIABLE = 1
    BEST_EFFORT = 2


class Durability(IntEnum):
    """``rmw_qos_durability_policy_e``."""

    SYSTEM_DEFAULT = 0
    TRANSIENT_LOCAL = 1
    VOLATILE = 2


class History(IntEnum):
    """``rmw_qos_history_policy_e``."""

    SYSTEM_DEFAULT = 0
    KEEP_LAST = 1
    KEEP_ALL = 2


class Liveliness(IntEnum):
    """``rmw_qos_liveliness_policy_e`` (2, MANUAL_BY_NODE, is deprecated upstream)."""

    SYSTEM_DEFAULT = 0
    AUTOMATIC = 1
    MANUAL_BY_TOPIC = 3


@dataclass(frozen=True)
class QoS:
    """An ``rmw_qos_profile_t`` as far as rmw_zenoh's token encodes it. Durations are
    (seconds, nanoseconds) pairs; ``depth`` is a sample count."""

    reliability: Reliability = Reliability.RELIABLE
    durability: Durability = Durability.VOLATILE
    history: History = History.KEEP_LAST
    depth: int = 10
    deadline: tuple[int, int] = DURATION_UNSPECIFIED
    lifespan: tuple[int, int] = DURATION_UNSPECIFIED
    liveliness: Liveliness = Liveliness.SYSTEM_DEFAULT
    liveliness_lease_duration: tuple[int, int] = DURATION_UNSPECIFIED

    def adapted(self) -> QoS:
        """The profile rmw_zenoh really uses and advertises (``QoS::best_available_qos``):
        system defaults become rmw_zenoh's defaults, depth 0 becomes 42, unspecified
        durations become infinite."""
        d = RMW_ZENOH_DEFAULT_QOS

        def duration(value):
            return DURATION_INFINITE if tuple(value) == DURATION_UNSPECIFIED else tuple(value)

        return QoS(
            reliability=(d.reliability if self.reliability == Reliability.SYSTEM_DEFAULT
                         else Reliability(self.reliability)),
            durability=(d.durability if self.durability == Durability.SYSTEM_DEFAULT
                        else Durability(self.durability)),
            history=(d.history if self.history == History.SYSTEM_DEFAULT
                     else History(self.history)),
            depth=d.depth if self.depth == 0 else self.depth,
            deadline=duration(self.deadline),
            lifespan=duration(self.lifespan),
            liveliness=(d.liveliness if self.liveliness == Liveliness.SYSTEM_DEFAULT
                        else Liveliness(self.liveliness)),
            liveliness_lease_duration=duration(self.liveliness_lease_duration),
        )


#: rmw_zenoh's own defaults (``qos.cpp``): what an empty token field stands for.
RMW_ZENOH_DEFAULT_QOS = QoS(Reliability.RELIABLE, Durability.VOLATILE, History.KEEP_LAST,
                            DEFAULT_DEPTH, DURATION_INFINITE, DURATION_INFINITE,
                            Liveliness.AUTOMATIC, DURATION_INFINITE)
#: ``rmw_qos_profile_default`` (rclcpp's ``QoS(10)``): RELIABLE, VOLATILE, KEEP_LAST 10.
DEFAULT_QOS = QoS(depth=10)
#: ``rmw_qos_profile_sensor_data`` (rclcpp's ``SensorDataQoS``): BEST_EFFORT, VOLATILE,
#: KEEP_LAST 5; what laser drivers publish scans with.
SENSOR_DATA_QOS = QoS(reliability=Reliability.BEST_EFFORT, depth=5)


def qos_key_expr(qos: QoS) -> str:
    """The QoS chunk of a publisher's or subscription's liveliness token for ``qos`` as
    rmw_zenoh advertises it (adapted first, see :meth:`QoS.adapted`): e.g. ``::,7:,:,:,,``
    for RELIABLE, VOLATILE, KEEP_LAST 7."""
    q, d = qos.adapted(), RMW_ZENOH_DEFAULT_QOS

    def field(value, default) -> str:
        return "" if value == default else str(int(value))

    return ":".join([
        field(q.reliability, d.reliability),
        field(q.durability, d.durability),
        f"{field(q.history, d.history)},{field(q.depth, d.depth)}",
        f"{field(q.deadline[0], d.deadline[0])},{field(q.deadline[1], d.deadline[1])}",
        f"{field(q.lifespan[0], d.lifespan[0])},{field(q.lifespan[1], d.lifespan[1])}",
        ",".join([field(q.liveliness, d.liveliness),
                  field(q.liveliness_lease_duration[0], d.liveliness_lease_duration[0]),
                  field(q.liveliness_lease_duration[1], d.liveliness_lease_duration[1])]),
    ])


def parse_qos_key_expr(text: str) -> QoS:
    """The inverse of :func:`qos_key_expr` (``keyexpr_to_qos``): empty fields are rmw_zenoh's
    defaults. A malformed string is a :class:`ValueError` naming what is wrong."""
    parts = text.split(":")
    groups = [p.split(",") for p in parts]
    if len(parts) != 6 or [len(g) for g in groups] != [1, 1, 2, 2, 2, 3]:
        raise ValueError(f"rmw_zenoh QoS {text!r}: expected 'rel:dur:hist,depth:dl_s,dl_ns:"
                         "ls_s,ls_ns:liveliness,lease_s,lease_ns'")
    d = RMW_ZENOH_DEFAULT_QOS

    def num(value: str, default: int, what: str) -> int:
        if value == "":
            return int(default)
        if not value.isdigit():
            raise ValueError(f"rmw_zenoh QoS {text!r}: {what} {value!r} is not a number")
        return int(value)

    def enum(cls, value: str, default, what: str):
        n = num(value, default, what)
        try:
            return cls(n)
        except ValueError:
            raise ValueError(f"rmw_zenoh QoS {text!r}: {what} {n} is not one of "
                             f"{', '.join(f'{m.value} ({m.name})' for m in cls)}") from None

    (rel,), (dur,), (hist, depth), (dl_s, dl_ns), (ls_s, ls_ns), (lv, lease_s, lease_ns) = groups
    return QoS(
        reliability=enum(Reliability, rel, d.reliability, "reliability"),
        durability=enum(Durability, dur, d.durability, "durability"),
        history=enum(History, hist, d.history, "history"),
        depth=num(depth, d.depth, "depth"),
        deadline=(num(dl_s, d.deadline[0], "deadline s"), num(dl_ns, d.deadline[1], "deadline ns")),
        lifespan=(num(ls_s, d.lifespan[0], "lifespan s"), num(ls_ns, d.lifespan[1], "lifespan ns")),
        liveliness=enum(Liveliness, lv, d.liveliness, "liveliness"),
        liveliness_lease_duration=(num(lease_s, d.liveliness_lease_duration[0], "lease s"),
                                   num(lease_ns, d.liveliness_lease_duration[1], "lease ns")),
    )


# ------------------------------------------------------------------------- names

_TOKEN = r"[A-Za-z_][A-Za-z0-9_]*"
_NODE_NAME = re.compile(rf"^{_TOKEN}$")
_NAMESPACE = re.compile(rf"^(/|(/{_TOKEN})+)$")
_RELATIVE_NAME = re.compile(rf"^{_TOKEN}(/{_TOKEN})*$")
_ROS_TYPE = re.compile(rf"^({_TOKEN})/msg/({_TOKEN})$")
_TYPE_HASH = re.compile(r"^RIHS01_[0-9a-f]{64}$")


def mangle(name: str) -> str:
    """``name`` with every '/' replaced by '%' (``mangle_name``): ``/robot1/scan`` ->
    ``%robot1%scan``."""
    return name.replace("/", SLASH_REPLACEMENT)


def check_node_name(name: str) -> str:
    """``name`` if it is a valid ROS node name (letters, digits, '_', not starting with a
    digit), else a :class:`ValueError` saying so."""
    if not _NODE_NAME.match(name):
        raise ValueError(f"ROS node name {name!r}: accepted: letters, digits and '_', not "
                         "starting with a digit (e.g. scanlines)")
    return name


def check_namespace(namespace: str) -> str:
    """``namespace`` normalised to ROS's absolute form: '' or '/' -> '/', 'robot1' ->
    '/robot1'; anything else not made of ROS name tokens is a :class:`ValueError`."""
    ns = "/" + namespace.strip("/") if namespace.strip("/") else "/"
    if not _NAMESPACE.match(ns) or "//" in namespace:
        raise ValueError(f"ROS namespace {namespace!r}: accepted: '/' or '/a/b' made of "
                         "letters, digits and '_' (a part not starting with a digit)")
    return ns


def fully_qualified_name(name: str, namespace: str = "/") -> str:
    """The fully qualified ROS name of topic ``name`` in node namespace ``namespace`` (as rcl
    expands it): ``scan`` in ``/`` -> ``/scan``, ``scan`` in ``/robot1`` -> ``/robot1/scan``,
    ``/scan`` anywhere -> ``/scan``. Private (``~``) and substitution (``{}``) names are
    not supported: a :class:`ValueError` names the accepted forms."""
    ns = check_namespace(namespace)
    relative = name[1:] if name.startswith("/") else name
    if not _RELATIVE_NAME.match(relative):
        raise ValueError(f"ROS topic name {name!r}: accepted: 'scan', 'a/scan' or '/a/scan', "
                         "letters, digits and '_' (a part not starting with a digit)")
    if name.startswith("/"):
        return name
    return f"{ns.rstrip('/')}/{relative}"


def dds_type_name(ros_type: str) -> str:
    """The DDS type name rmw_zenoh puts in keys for message type ``ros_type``
    (``_create_type_name``): ``sensor_msgs/msg/LaserScan`` ->
    ``sensor_msgs::msg::dds_::LaserScan_``."""
    m = _ROS_TYPE.match(ros_type)
    if not m:
        raise ValueError(f"ROS message type {ros_type!r}: accepted: 'package/msg/Name' "
                         "(e.g. sensor_msgs/msg/LaserScan)")
    return f"{m[1]}::msg::dds_::{m[2]}_"


def _check_type_hash(type_hash: str) -> str:
    if not _TYPE_HASH.match(type_hash):
        raise ValueError(f"type hash {type_hash!r}: accepted: 'RIHS01_' and 64 lower-case hex "
                         "digits (REP 2011)")
    return type_hash


def _check_domain(domain_id: int) -> int:
    if isinstance(domain_id, bool) or not isinstance(domain_id, int) or domain_id < 0:
        raise ValueError(f"ROS domain id {domain_id!r}: accepted: an integer >= 0 "
                         "(ROS_DOMAIN_ID, 0 by default)")
    return domain_id


# ------------------------------------------------------------------------- keys

def topic_key_expr(domain_id: int, topic: str, type_name: str, type_hash: str) -> str:
    """The Zenoh key a publisher puts its samples on and a subscription listens to:
    ``<domain_id>/<topic without leading or trailing '/'>/<type_name>/<type_hash>``, e.g.
    ``0/scan/sensor_msgs::msg::dds_::LaserScan_/RIHS01_...``. ``topic`` is fully qualified
    (see :func:`fully_qualified_name`), ``type_name`` a DDS type name (:func:`dds_type_name`)."""
    return (f"{_check_domain(domain_id)}/{topic.strip('/')}/{type_name}/"
            f"{_check_type_hash(type_hash)}")


def node_token_key_expr(domain_id: int, zid: str, node_id: int, node_name: str,
                        namespace: str = "/", enclave: str = "/") -> str:
    """The liveliness token of a node: ``@ros2_lv/<domain>/<zid>/<node id>/<node id>/NN/
    <enclave>/<namespace>/<node name>``, names mangled (``%`` for ``/``)."""
    return "/".join([ADMIN_SPACE, str(_check_domain(domain_id)), zid, str(node_id),
                     str(node_id), EntityKind.NODE.value, mangle(enclave),
                     mangle(check_namespace(namespace)), mangle(check_node_name(node_name))])


def endpoint_token_key_expr(kind: EntityKind, domain_id: int, zid: str, node_id: int,
                            entity_id: int, node_name: str, topic: str, type_name: str,
                            type_hash: str, qos: QoS, namespace: str = "/",
                            enclave: str = "/") -> str:
    """The liveliness token of a publisher (``kind`` MP), subscription (MS), service (SS) or
    client (SC): the node's chunks with ``entity_id`` and ``kind``, then the mangled fully
    qualified ``topic``, ``type_name``, ``type_hash`` and :func:`qos_key_expr` of ``qos``."""
    kind = EntityKind(kind)
    if kind is EntityKind.NODE:
        raise ValueError("endpoint_token_key_expr: kind NN is a node: use node_token_key_expr")
    return "/".join([ADMIN_SPACE, str(_check_domain(domain_id)), zid, str(node_id),
                     str(entity_id), kind.value, mangle(enclave),
                     mangle(check_namespace(namespace)), mangle(check_node_name(node_name)),
                     mangle(topic), mangle(type_name), mangle(_check_type_hash(type_hash)),
                     qos_key_expr(qos)])


def publisher_token_key_expr(domain_id: int, zid: str, node_id: int, publisher_id: int,
                             node_name: str, topic: str, type_name: str, type_hash: str,
                             qos: QoS, namespace: str = "/", enclave: str = "/") -> str:
    """:func:`endpoint_token_key_expr` for a publisher (``MP``)."""
    return endpoint_token_key_expr(EntityKind.PUBLISHER, domain_id, zid, node_id, publisher_id,
                                   node_name, topic, type_name, type_hash, qos,
                                   namespace=namespace, enclave=enclave)


def entity_gid(token_key_expr: str) -> bytes:
    """The 16-byte GID rmw_zenoh gives the entity whose liveliness token is
    ``token_key_expr``: XXH3-128 (seed 0) of its UTF-8 bytes, low 64 bits then high 64 bits,
    each little-endian. ROS tools report it for the publisher; it goes in every attachment."""
    return xxhash.xxh3_128_intdigest(token_key_expr.encode()).to_bytes(GID_SIZE, "little")


# ------------------------------------------------------------------------- attachment

#: int64 LE sequence number, int64 LE timestamp (ns), LEB128 length 16, 16 GID bytes.
_ATTACHMENT = struct.Struct(f"<qqB{GID_SIZE}s")
#: Bytes of an encoded attachment (33).
ATTACHMENT_SIZE = _ATTACHMENT.size


@dataclass(frozen=True)
class Attachment:
    """What rmw_zenoh attaches to each sample: ``sequence_number`` (per publisher, from 1),
    ``source_timestamp`` (ns since the UNIX epoch), ``source_gid`` (16 bytes)."""

    sequence_number: int
    source_timestamp: int
    source_gid: bytes


def encode_attachment(sequence_number: int, source_timestamp_ns: int, gid: bytes) -> bytes:
    """The 33-byte attachment of one sample (zenoh-ext serialization of int64, int64 and
    the GID as a byte sequence, as ``AttachmentData::serialize_to_zbytes``)."""
    if len(gid) != GID_SIZE:
        raise ValueError(f"attachment GID: {len(gid)} bytes; accepted: {GID_SIZE}")
    return _ATTACHMENT.pack(sequence_number, source_timestamp_ns, GID_SIZE, bytes(gid))


def decode_attachment(data: bytes) -> Attachment:
    """The :class:`Attachment` in ``data`` (what :func:`encode_attachment` makes); wrong
    length or GID length is a :class:`ValueError` saying which."""
    data = bytes(data)
    if len(data) != ATTACHMENT_SIZE:
        raise ValueError(f"rmw_zenoh attachment: {len(data)} bytes; expected {ATTACHMENT_SIZE}")
    seq, stamp, gid_len, gid = _ATTACHMENT.unpack(data)
    if gid_len != GID_SIZE:
        raise ValueError(f"rmw_zenoh attachment: GID length {gid_len}; expected {GID_SIZE}")
    return Attachment(seq, stamp, gid)


# ------------------------------------------------------------------------- entities

@dataclass(frozen=True)
class Entity:
    """One ROS entity's Zenoh names: its liveliness ``token`` key, its ``gid`` (from the
    token) and, for a publisher, the data ``key`` it puts samples on (None for a node)."""

    token: str
    gid: bytes
    key: str | None = None


def node_entity(domain_id: int, zid: str, node_id: int, node_name: str,
                namespace: str = "/", enclave: str = "/") -> Entity:
    """The node's token and GID (see :func:`node_token_key_expr`)."""
    token = node_token_key_expr(domain_id, zid, node_id, node_name, namespace, enclave)
    return Entity(token, entity_gid(token))


def publisher_entity(domain_id: int, zid: str, node_id: int, publisher_id: int, node_name: str,
                     topic: str, ros_type: str, type_hash: str, qos: QoS,
                     namespace: str = "/", enclave: str = "/") -> Entity:
    """A publisher's data key, token and GID for ``topic`` (relative to ``namespace`` or
    absolute) of message type ``ros_type`` (``sensor_msgs/msg/LaserScan``) with REP 2011
    hash ``type_hash`` and ``qos``. ``publisher_id`` must differ from the node's id and from
    the other entities' of the same session (rmw_zenoh counts them up per context)."""
    fqn = fully_qualified_name(topic, namespace)
    type_name = dds_type_name(ros_type)
    token = publisher_token_key_expr(domain_id, zid, node_id, publisher_id, node_name, fqn,
                                     type_name, type_hash, qos, namespace, enclave)
    return Entity(token, entity_gid(token), topic_key_expr(domain_id, fqn, type_name, type_hash))
