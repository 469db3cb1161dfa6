"""Child process that turns binary rows into CSV text (``python -m orchestration._csv_writer``).

Formatting a float with ``repr`` costs about 0.7 µs here, so a 38-column row costs ~26 µs:
as much as all the rest of a step. The run packs each row into 8-byte doubles and this process,
on the other core, formats and writes them. Rows arrive in whole-row chunks; at end of input
(the run closed the pipe, or died) every whole row received is written, so a run killed at any
moment leaves a CSV of whole rows.

Usage: ``python -m orchestration._csv_writer PATH NCOLS`` with the header already in PATH.
"""

from __future__ import annotations

import sys


def main(argv: list[str]) -> int:
    path, ncols = argv[0], int(argv[1])
    row_bytes = 8 * ncols
    source = sys.stdin.buffer
    pending = b""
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
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
