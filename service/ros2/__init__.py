"""ROS 2 interop without ROS: message definitions, CDR, RIHS01 type hashes.

- :mod:`service.ros2.messages`: the ``.msg`` definitions (ROS 2 Jazzy) of
  ``sensor_msgs/msg/LaserScan`` and ``visualization_msgs/msg/MarkerArray`` and the types
  they contain; the ``ros2msg`` schema text of a type.
- :mod:`service.ros2.cdr`: CDR (little-endian, XCDR1 as Fast-CDR writes it) encoders
  of a LaserScan from a :class:`driver.scan.Scan` and of a MarkerArray from its lines.
- :mod:`service.ros2.typehash`: RIHS01 type hashes (REP 2011) computed from the definitions.
- :mod:`service.ros2.rmw_zenoh`: rmw_zenoh's wire conventions (keys, liveliness tokens,
  GIDs, attachments) as pure functions.
"""
