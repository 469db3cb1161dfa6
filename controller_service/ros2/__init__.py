"""ROS 2 over Zenoh, natively: the wire format of ``rmw_zenoh_cpp`` and the nodes built on it.

- :mod:`.wire`: type names, RIHS01 type hashes, CDR (through ``rosbags``), key expressions,
  attachments, liveliness tokens and their QoS field, as ``rmw_zenoh_cpp`` writes them.
- :mod:`.messages`: the standard messages this bench exchanges, built and read.
- :mod:`.graph`: a ROS 2 node on a Zenoh session: its tokens, publishers and subscriptions.
- :mod:`.controller`: ``wmr-controller --ros2``, a control law as a ROS 2 node.

See ``docs/ros2.md``.
"""
