"""The live view: a run (or a sweep) served over the Foxglove WebSocket protocol as it goes.

- :mod:`.channels`: what is streamed (the ``--record mcap`` topics, the run's status and
  timing, a sweep's progress), with the schemas the channels advertise;
- :mod:`.stream`: :class:`LiveStream`, the run's side: it starts the server process, hands it
  decimated step values without ever waiting (``--live-rate``), and collects its counters
  for metrics.json's ``live`` block;
- ``_server``: the server process (``foxglove-sdk``): derives each state's rows with the
  recorder's code, encodes and publishes them, replays the latest of each channel to a client
  that subscribes;
- :mod:`.layout`: the Foxglove layout shipped as ``docs/foxglove/wmr-cosim-layout.json``.

docs/live.md is the user's side of it.
"""

from .channels import JSON_TOPICS, RUN_TOPICS, SWEEP_TOPICS, SUBPROTOCOL
from .stream import DEFAULT_RATE_HZ, LiveError, LiveStream

__all__ = ["LiveStream", "LiveError", "DEFAULT_RATE_HZ", "RUN_TOPICS", "SWEEP_TOPICS", "JSON_TOPICS", "SUBPROTOCOL"]
