"""Recorders: the files a run is written to.

- :mod:`.csv`: ``timeseries.csv``, every row, streamed as the run goes (always, with an
  output directory); ``_csv_writer`` is the child process that formats it.
- :mod:`.mcap`: ``run.mcap``, a rosbag2 MCAP file of standard ROS 2 messages, written from
  the finished run (``--record mcap``).
"""

#: The formats ``--record`` accepts.
RECORD_FORMATS = ("mcap",)
