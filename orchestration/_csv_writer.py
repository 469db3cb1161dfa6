"""Child process that turns binary rows into CSV text (``python -m orchestration._csv_writer``).

Formatting a float with ``repr`` costs about 0.7 µs here, so a 38-column row costs ~26 µs:
as much as all the rest of a step. The run packs each row into 8-byte doubles and this process,
on the other core, formats and writes them. Rows arrive in whole-row chunks; at end of input
(the run closed the pipe, or died) every whole row received is written, so a run killed at any
moment leaves a CSV of whole rows.

An orderly close ends the input with ``END_MARKER``. Input that ends without it means the run
died (SIGKILL, say): the writer then marks the run's ``metrics.json`` (the optional third
argument), if it still says ``running``, with status ``killed`` and the number of whole rows
on disk, so the directory says how the run ended.

Usage: ``python -m orchestration._csv_writer PATH NCOLS [METRICS_JSON]`` with the header
already in PATH.
"""

from __future__ import annotations

import json
import os
import sys

#: Sent by the run before closing the pipe; 8 bytes, so never a whole row.
END_MARKER = b"WMR-END!"


def _mark_killed(metrics_path: str, rows: int) -> None:
    try:
        with open(metrics_path, encoding="utf-8") as f:
            document = json.load(f)
    except (OSError, ValueError):
        return
    if document.get("status") != "running":
        return
    document.update(status="killed", steps=rows,
                    message=f"the orchestrator died without closing the run; {rows} whole rows were written")
    tmp = os.path.join(os.path.dirname(metrics_path), ".metrics.json.killed.tmp")
    with open(tmp, "w", encoding="utf-8") as f:
        json.dump(document, f, indent=2)
        f.write("\n")
    os.replace(tmp, metrics_path)


def main(argv: list[str]) -> int:
    path, ncols = argv[0], int(argv[1])
    metrics_path = argv[2] if len(argv) > 2 else None
    row_bytes = 8 * ncols
    source = sys.stdin.buffer
    pending = b""
    rows = 0
    with open(path, "a", encoding="ascii", newline="") as out:
        while True:
            chunk = source.read1(1 << 16) if hasattr(source, "read1") else source.read(1 << 16)
            if not chunk:
                break
            data = pending + chunk
            whole = len(data) - len(data) % row_bytes
            pending = data[whole:]
            if not whole:
                continue
            values = memoryview(data[:whole]).cast("d").tolist()
            lines = [",".join(map(repr, values[i:i + ncols])) for i in range(0, len(values), ncols)]
            out.write("\n".join(lines) + "\n")
            out.flush()
            rows += len(lines)
    if pending != END_MARKER and metrics_path is not None:
        _mark_killed(metrics_path, rows)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
