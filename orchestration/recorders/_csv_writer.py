"""Child process that turns binary rows into CSV text (``python -m orchestration._csv_writer``).

The run hands over blocks of rows as 8-byte doubles and this process, on the other core,
formats and writes them (:func:`format_rows`). Rows arrive in whole-row chunks; at end of input
(the run closed the pipe, or died) every whole row received is written, so a run killed at any
moment leaves a CSV of whole rows.

An orderly close ends the input with ``END_MARKER``. Input that ends without it means the run
died (SIGKILL, say): the writer then marks the run's ``metrics.json`` (the optional third
argument), if it still says ``running``, with status ``killed`` and the number of whole rows
on disk, so the directory says how the run ended.

With ``--derive PARAMETERS`` (JSON of ``orchestration.recorders.derive.DeriveParameters``) the input is
the run's *raw* step values instead (NCOLS of them a row): this process derives each block into
rows (``orchestration.recorders.derive.BlockDeriver``: errors, metric sums, figure rows) before writing
it, and after ``END_MARKER`` writes the deriver's state to stdout (pickle) for the run to adopt.
So the run's loop only packs its values; the array math runs on the other core.

Usage: ``python -m orchestration.recorders._csv_writer PATH NCOLS [METRICS_JSON] [--derive PARAMETERS]``
with the header already in PATH.
"""

from __future__ import annotations

import json
import os
import signal
import sys

#: Sent by the run before closing the pipe; 8 bytes, so never a whole row.
END_MARKER = b"WMR-END!"

# +inf and -inf as little-endian doubles; finding either byte pattern anywhere in a block
# (even astride two numbers) only sends the block down the slow path, never a wrong one
_INFINITIES = (b"\x00\x00\x00\x00\x00\x00\xf0\x7f", b"\x00\x00\x00\x00\x00\x00\xf0\xff")


def format_rows(data, ncols: int) -> bytes:
    """CSV lines of whole rows of ``ncols`` little-endian doubles, each in its shortest exact form.

    ``data`` is any bytes-like object (a block as the run packs it, or a float64 array of
    shape (n, ncols)). orjson formats a float in its shortest round-trip digits (the digits
    of ``repr``) an order of magnitude faster than ``repr`` and ``join``, which made the CSV
    writer the slowest part of a run. The text differs
    from ``repr`` only in how small exponents are written (``0.00001``, ``2.5e-7``); every
    number reads back to the same double. JSON has no NaN or infinity: orjson writes both as
    null, so null is written as ``nan``, and a block holding an infinity (a diverging run) is
    formatted with ``repr``. No numpy here: this runs in a child process that must start fast.
    """
    view = memoryview(data)
    if not view.nbytes:
        return b""
    raw = bytes(view.cast("B"))
    values = memoryview(raw).cast("d").tolist()
    # whole rows only (the input is); zip makes them a third faster than slices
    rows = list(zip(*[iter(values)] * ncols))
    if any(pattern in raw for pattern in _INFINITIES):
        return ("\n".join(",".join(map(repr, row)) for row in rows) + "\n").encode("ascii")
    import orjson   # here, not at import: wmr-cosim starts without the [bench] extra, to say it is missing

    text = b"\n".join(orjson.dumps(rows)[2:-2].split(b"],["))
    if b"null" in text:
        text = b"nan".join(text.split(b"null"))   # split + join: twice as fast as replace here
    return text + b"\n"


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
    # Ctrl-C reaches the whole process group: the run ends "interrupted" and closes the input
    # with END_MARKER, and this process must live to write the rest and hand the sums back
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    deriver = None
    if "--derive" in argv:
        at = argv.index("--derive")
        import numpy as np   # only in this mode: the plain writer must start fast

        from orchestration.recorders.derive import BlockDeriver, DeriveParameters

        deriver = BlockDeriver(DeriveParameters.from_json(argv[at + 1]))
        argv = argv[:at] + argv[at + 2:]
    path, ncols = argv[0], int(argv[1])
    metrics_path = argv[2] if len(argv) > 2 else None
    row_bytes = 8 * ncols
    source = sys.stdin.buffer
    pending = b""
    rows = 0
    with open(path, "ab") as out:
        while True:
            chunk = source.read1(1 << 20) if hasattr(source, "read1") else source.read(1 << 20)
            if not chunk:
                break
            data = pending + chunk
            whole = len(data) - len(data) % row_bytes
            pending = data[whole:]
            if not whole:
                continue
            block = memoryview(data)[:whole]
            if deriver is not None:
                block = deriver.derive(np.frombuffer(block, dtype="<f8").reshape(-1, ncols))
                out.write(format_rows(block, deriver.ncols))
            else:
                out.write(format_rows(block, ncols))
            out.flush()
            rows += whole // row_bytes
    if pending != END_MARKER:
        if metrics_path is not None:
            _mark_killed(metrics_path, rows)
    elif deriver is not None:
        import pickle

        sys.stdout.buffer.write(pickle.dumps(deriver.result(), protocol=pickle.HIGHEST_PROTOCOL))
        sys.stdout.buffer.flush()
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
