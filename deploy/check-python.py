"""Refuse a Python that other users cannot run: ``make install-controller`` / ``install-plant``.

Run by the interpreter it checks (``$(PYTHON) deploy/check-python.py NAME [HINT]``). The
service runs as its own user (``wmr``) and a plant machine's runs as theirs, so the interpreter,
its real path (a venv's ``python`` is a link to the Python that made it), its standard library and
its site-packages must be readable by users other than the one installing: every folder on the
way enterable (``o+x``), the interpreter and those folders readable (``o+r``). A pyenv Python in
/root (mode 0700) is the usual mistake: the service then fails with ``Permission denied``.
Exits 1 naming the first folder or file in the way and its mode; 0 when there is none.
"""

from __future__ import annotations

import os
import stat
import sys
import sysconfig


def blocked(path: str) -> tuple[str, int] | None:
    """The first of ``path``'s folders, or ``path`` itself, that other users cannot get through, and its mode.

    Parameters
    ----------
    path : str
        An absolute path: the folders on the way must be enterable by others (``o+x``), ``path``
        itself readable and enterable or runnable (``o+rx``: a file to run, a folder Python lists).

    Returns
    -------
    (str, int) or None
        The path in the way and its ``st_mode``; None when others can use ``path``.
    """
    parts = path.split(os.sep)
    for end in range(1, len(parts) + 1):
        here = os.sep.join(parts[:end]) or os.sep
        mode = os.stat(here).st_mode
        need = stat.S_IXOTH | (stat.S_IROTH if end == len(parts) else 0)
        if mode & need != need:
            return here, mode
    return None


def main(argv: list[str]) -> int:
    """Check ``sys.executable``; ``argv``: the name the user gave it, and what to do when refused."""
    name = argv[1] if len(argv) > 1 else sys.executable
    hint = argv[2] if len(argv) > 2 else "expected a Python every user can run, e.g. PYTHON=/usr/bin/python3"
    executable = os.path.abspath(sys.executable)
    places = [executable, os.path.realpath(executable), sysconfig.get_path("stdlib"), sysconfig.get_path("purelib")]
    for path in places:
        if not os.path.exists(path):   # a site-packages folder not made yet
            continue
        found = blocked(path)
        if found is not None:
            here, mode = found
            what = "read" if here == path else "entered"
            print(f"make: {name}: {here} ({stat.filemode(mode)}) cannot be {what} by other users, so the service's "
                  f"user (or a plant machine's run user) could not use this Python (it needs {path}); {hint}",
                  file=sys.stderr)
            return 1
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv))
