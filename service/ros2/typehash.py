"""RIHS01 type hashes (REP 2011) of the messages in :mod:`service.ros2.messages`.

ROS 2 (rosidl_generator_type_description) hashes a message type as follows:
the type's description (its name and fields, each field's name and type:
a type id, array capacity, string capacity and nested type name; default
values and constants left out) and the descriptions of every type it refers
to, directly or not, sorted by name, are written as JSON with the keys in the
order below, ``", "`` and ``": "`` as separators, ASCII only; the hash is the
SHA-256 of that text, written ``RIHS01_`` and 64 hex digits. rmw_zenoh puts it
in every key expression and liveliness token; a subscriber whose hash differs
does not match.
"""

from __future__ import annotations

import hashlib
import json
from functools import cache

from service.ros2.messages import DEFINITIONS, PRIMITIVES, base_type, dependencies, fields, resolve

#: type_description_interfaces/msg/FieldType: the id of each primitive type.
FIELD_TYPE_IDS = {
    "nested": 1, "int8": 2, "uint8": 3, "int16": 4, "uint16": 5, "int32": 6, "uint32": 7,
    "int64": 8, "uint64": 9, "float32": 10, "float64": 11, "char": 13, "wchar": 14,
    "bool": 15, "byte": 16, "string": 17, "wstring": 18,
}
#: Added to the id for a fixed array ``T[N]``, a bounded sequence ``T[<=N]`` and an
#: unbounded sequence ``T[]``.
ARRAY_OFFSET, BOUNDED_SEQUENCE_OFFSET, UNBOUNDED_SEQUENCE_OFFSET = 48, 96, 144
#: Added to the string ids for ``string<=N``: BOUNDED_STRING 21, BOUNDED_WSTRING 22.
_BOUNDED_STRING = {"string": 21, "wstring": 22}


def _field_type(type_text: str, package: str) -> dict:
    """The ``FieldType`` of a field written ``type_text`` in ``package``."""
    base = base_type(type_text)
    string_capacity = 0
    if base in PRIMITIVES:
        if "<=" in type_text.split("[", 1)[0]:
            string_capacity = int(type_text.split("[", 1)[0].split("<=", 1)[1])
            type_id = _BOUNDED_STRING[base]
        else:
            type_id = FIELD_TYPE_IDS[base]
        nested = ""
    else:
        type_id = FIELD_TYPE_IDS["nested"]
        nested = resolve(type_text, package)
    capacity = 0
    if "[" in type_text:
        inside = type_text.split("[", 1)[1].rstrip("]")
        if inside == "":
            type_id += UNBOUNDED_SEQUENCE_OFFSET
        elif inside.startswith("<="):
            type_id += BOUNDED_SEQUENCE_OFFSET
            capacity = int(inside[2:])
        else:
            type_id += ARRAY_OFFSET
            capacity = int(inside)
    return {"type_id": type_id, "capacity": capacity, "string_capacity": string_capacity,
            "nested_type_name": nested}


def individual_description(type_name: str) -> dict:
    """``IndividualTypeDescription`` of ``type_name`` (default values left out)."""
    package = type_name.split("/", 1)[0]
    described = [{"name": name, "type": _field_type(type_text, package)}
                 for type_text, name in fields(type_name)]
    if not described:  # as rosidl makes an empty message a valid IDL struct
        described = [{"name": "structure_needs_at_least_one_member",
                      "type": _field_type("uint8", package)}]
    return {"type_name": type_name, "fields": described}


def hashable_description(type_name: str) -> dict:
    """The ``TypeDescription`` that is hashed: the type and the types it refers to, sorted."""
    return {"type_description": individual_description(type_name),
            "referenced_type_descriptions": [individual_description(t)
                                             for t in sorted(dependencies(type_name))]}


def hashable_text(type_name: str) -> str:
    """The exact JSON text ROS 2 hashes for ``type_name``."""
    return json.dumps(hashable_description(type_name), ensure_ascii=True, allow_nan=False,
                      indent=None, separators=(", ", ": "), sort_keys=False)


@cache
def type_hash(type_name: str) -> str:
    """``RIHS01_<64 hex digits>`` of ``type_name`` (one of :data:`DEFINITIONS`)."""
    if type_name not in DEFINITIONS:
        raise KeyError(f"no message definition for {type_name!r}; known: "
                       + ", ".join(sorted(DEFINITIONS)))
    return "RIHS01_" + hashlib.sha256(hashable_text(type_name).encode("utf-8")).hexdigest()


__all__ = ["FIELD_TYPE_IDS", "hashable_description", "hashable_text", "individual_description",
           "type_hash"]
