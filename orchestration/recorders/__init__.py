"""Recorders that write a finished run in other formats (``--record``).

- :mod:`.mcap`: ``run.mcap``, a rosbag2 MCAP file of standard ROS 2 messages.
"""

#: The formats ``--record`` accepts.
RECORD_FORMATS = ("mcap",)
