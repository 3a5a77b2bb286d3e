"""The ROS 2 message definitions scanlines writes, as ROS 2 Jazzy ships them.

The ``.msg`` texts below are interface facts of ros2/common_interfaces and
ros2/rcl_interfaces (``sensor_msgs``, ``visualization_msgs``, ``std_msgs``,
``geometry_msgs``, ``builtin_interfaces``; Jazzy), with the long comments cut
to their first line: fields, their order, types and constants are as
published. They are what the CDR encoder (:mod:`service.ros2.cdr`) lays out,
what the RIHS01 type hashes (:mod:`service.ros2.typehash`) are computed from,
and the ``ros2msg`` schema text of an MCAP channel (:func:`schema_text`).

Types are named as ROS 2 names them, ``package/msg/Type``; a field's type is
written as in the ``.msg`` file (``Header`` inside ``std_msgs``, ``std_msgs/Header``
elsewhere).
"""

from __future__ import annotations

LASER_SCAN = "sensor_msgs/msg/LaserScan"
MARKER_ARRAY = "visualization_msgs/msg/MarkerArray"
MARKER = "visualization_msgs/msg/Marker"

#: ``package/msg/Type`` -> the ``.msg`` text.
DEFINITIONS: dict[str, str] = {
    "builtin_interfaces/msg/Time": """\
# This message communicates ROS Time defined here:
# https://design.ros2.org/articles/clock_and_time.html

# The seconds component, valid over all int32 values.
int32 sec

# The nanoseconds component, valid in the range [0, 1e9), to be added to the seconds component.
uint32 nanosec
""",
    "builtin_interfaces/msg/Duration": """\
# Duration defines a period between two time points.
# Messages of this datatype are of ROS Time following this design:
# https://design.ros2.org/articles/clock_and_time.html

# The seconds component, valid over all int32 values.
int32 sec

# The nanoseconds component, valid in the range [0, 1e9), to be added to the seconds component.
uint32 nanosec
""",
    "std_msgs/msg/Header": """\
# Standard metadata for higher-level stamped data types.
# This is generally used to communicate timestamped data
# in a particular coordinate frame.

# Two-integer timestamp that is expressed as seconds and nanoseconds.
builtin_interfaces/Time stamp

# Transform frame with which this data is associated.
string frame_id
""",
    "std_msgs/msg/ColorRGBA": """\
float32 r
float32 g
float32 b
float32 a
""",
    "geometry_msgs/msg/Point": """\
# This contains the position of a point in free space
float64 x
float64 y
float64 z
""",
    "geometry_msgs/msg/Quaternion": """\
# This represents an orientation in free space in quaternion form.

float64 x 0
float64 y 0
float64 z 0
float64 w 1
""",
    "geometry_msgs/msg/Pose": """\
# A representation of pose in free space, composed of position and orientation.

Point position
Quaternion orientation
""",
    "geometry_msgs/msg/Vector3": """\
# This represents a vector in free space.

# This is semantically different than a point.
# A vector is always anchored at the origin.
# When a transform is applied to a vector, only the rotational component is applied.

float64 x
float64 y
float64 z
""",
    "sensor_msgs/msg/CompressedImage": """\
# This message contains a compressed image.

std_msgs/Header header # Header timestamp should be acquisition time of image
                             # Header frame_id should be optical frame of camera

string format                # Specifies the format of the data

uint8[] data                 # Compressed image buffer
""",
    "sensor_msgs/msg/LaserScan": """\
# Single scan from a planar laser range-finder
#
# If you have another ranging device with different behavior (e.g. a sonar
# array), please find or create a different message, since applications
# will make fairly laser-specific assumptions about this data

std_msgs/Header header # timestamp in the header is the acquisition time of
                             # the first ray in the scan.
                             #
                             # in frame frame_id, angles are measured around
                             # the positive Z axis (counterclockwise, if Z is up)
                             # with zero angle being forward along the x axis

float32 angle_min            # start angle of the scan [rad]
float32 angle_max            # end angle of the scan [rad]
float32 angle_increment      # angular distance between measurements [rad]

float32 time_increment       # time between measurements [seconds] - if your scanner
                             # is moving, this will be used in interpolating position
                             # of 3d points
float32 scan_time            # time between scans [seconds]

float32 range_min            # minimum range value [m]
float32 range_max            # maximum range value [m]

float32[] ranges             # range data [m]
                             # (Note: values < range_min or > range_max should be discarded)
float32[] intensities        # intensity data [device-specific units].  If your
                             # device does not provide intensities, please leave
                             # the array empty.
""",
    "visualization_msgs/msg/UVCoordinate": """\
# Location of the pixel as a ratio of the width of a 2D texture.
# Values should be in range: [0.0-1.0].
float32 u
float32 v
""",
    "visualization_msgs/msg/MeshFile": """\
# Used to send raw mesh files.

# The filename is used for both debug purposes and to provide a file extension
# for whatever parser is used.
string filename

# This stores the raw text or binary data of the mesh file.
uint8[] data
""",
    "visualization_msgs/msg/Marker": """\
# See:
#  - http://www.ros.org/wiki/rviz/DisplayTypes/Marker
#  - http://www.ros.org/wiki/rviz/Tutorials/Markers%3A%20Basic%20Shapes
#
# for more information on using this message with rviz.

int32 ARROW=0
int32 CUBE=1
int32 SPHERE=2
int32 CYLINDER=3
int32 LINE_STRIP=4
int32 LINE_LIST=5
int32 CUBE_LIST=6
int32 SPHERE_LIST=7
int32 POINTS=8
int32 TEXT_VIEW_FACING=9
int32 MESH_RESOURCE=10
int32 TRIANGLE_LIST=11

int32 ADD=0
int32 MODIFY=0
int32 DELETE=2
int32 DELETEALL=3

# Header for timestamp and frame id.
std_msgs/Header header
# Namespace in which to place the object.
# Used in conjunction with id to create a unique name for the object.
string ns
# Object ID used in conjunction with the namespace for manipulating and deleting the object later.
int32 id
# Type of object.
int32 type
# Action to take; one of:
#  - 0 add/modify an object
#  - 1 (deprecated)
#  - 2 deletes an object (with the given ns and id)
#  - 3 deletes all objects (or those with the given ns if any)
int32 action
# Pose of the object with respect the frame_id specified in the header.
geometry_msgs/Pose pose
# Scale of the object; 1,1,1 means default (usually 1 meter square).
geometry_msgs/Vector3 scale
# Color of the object; in the range: [0.0-1.0]
std_msgs/ColorRGBA color
# How long the object should last before being automatically deleted.
# 0 indicates forever.
builtin_interfaces/Duration lifetime
# If this marker should be frame-locked, i.e. retransformed into its frame every timestep.
bool frame_locked

# Only used if the type specified has some use for them (eg. POINTS, LINE_STRIP, etc.)
geometry_msgs/Point[] points
# Only used if the type specified has some use for them (eg. POINTS, LINE_STRIP, etc.)
# The number of colors provided must either be 0 or equal to the number of points provided.
# NOTE: alpha is not yet used
std_msgs/ColorRGBA[] colors

# Texture resource is a special URI that can either reference a texture file in
# a format acceptable to (resource retriever)[https://docs.ros.org/en/rolling/p/resource_retriever/]
# or an embedded texture via a string matching the format:
#   "embedded://texture_name"
string texture_resource
# An image to be loaded into the rendering engine as the texture for this marker.
# This will be used iff texture_resource is set to embedded.
sensor_msgs/CompressedImage texture
# Location of each vertex within the texture; in the range: [0.0-1.0]
UVCoordinate[] uv_coordinates

# Only used for text markers
string text

# Only used for MESH_RESOURCE markers.
# Similar to texture_resource, mesh_resource uses resource retriever to load a mesh.
# Optionally, a mesh file can be sent in-message via the mesh_file field. If doing so,
# use the following format for mesh_resource:
#   "embedded://mesh_name"
string mesh_resource
MeshFile mesh_file
bool mesh_use_embedded_materials
""",
    "visualization_msgs/msg/MarkerArray": """\
Marker[] markers
""",
}

#: The ``.msg`` primitive types (``byte`` and ``char`` are ``uint8`` aliases in ROS 2).
PRIMITIVES = frozenset({
    "bool", "byte", "char", "int8", "uint8", "int16", "uint16", "int32", "uint32",
    "int64", "uint64", "float32", "float64", "string", "wstring",
})


def fields(type_name: str) -> list[tuple[str, str]]:
    """The fields of ``type_name`` in order, as ``(type as written, name)``; constants,
    comments and default values left out."""
    out = []
    for raw in DEFINITIONS[type_name].splitlines():
        line = raw.split("#", 1)[0].strip()
        if not line:
            continue
        type_text, rest = line.split(None, 1)
        name = rest.split(None, 1)[0]
        if "=" in name:  # a constant: "int32 LINE_LIST=5"
            continue
        out.append((type_text, name))
    return out


def resolve(type_text: str, package: str) -> str:
    """The full name of a nested type as written in ``package``'s ``.msg`` file, array
    suffix removed: ``Header`` in std_msgs -> ``std_msgs/msg/Header``,
    ``geometry_msgs/Point[]`` -> ``geometry_msgs/msg/Point``."""
    base = type_text.split("[", 1)[0]
    if "/" not in base:
        return f"{package}/msg/{base}"
    pkg, name = base.split("/")[0], base.split("/")[-1]
    return f"{pkg}/msg/{name}"


def base_type(type_text: str) -> str:
    """``float32[]`` -> ``float32``; ``string<=5`` -> ``string``."""
    return type_text.split("[", 1)[0].split("<=", 1)[0]


def dependencies(type_name: str) -> list[str]:
    """Every type ``type_name`` refers to, directly or not, each once, in first-use order."""
    seen: list[str] = []

    def visit(name: str) -> None:
        package = name.split("/", 1)[0]
        for type_text, _ in fields(name):
            if base_type(type_text) in PRIMITIVES:
                continue
            nested = resolve(type_text, package)
            if nested not in seen:
                seen.append(nested)
                visit(nested)

    visit(type_name)
    return seen


def schema_text(type_name: str) -> str:
    """The ``ros2msg`` schema of ``type_name`` as MCAP and rosbag2 write it: its ``.msg``
    text, then each type it refers to after a ``=`` line and ``MSG: package/Type``."""
    parts = [DEFINITIONS[type_name].rstrip("\n")]
    for dep in dependencies(type_name):
        package, _, name = dep.split("/")
        parts.append("=" * 80 + f"\nMSG: {package}/{name}\n" + DEFINITIONS[dep].rstrip("\n"))
    return "\n".join(parts) + "\n"


__all__ = ["DEFINITIONS", "LASER_SCAN", "MARKER", "MARKER_ARRAY", "PRIMITIVES", "base_type",
           "dependencies", "fields", "resolve", "schema_text"]
