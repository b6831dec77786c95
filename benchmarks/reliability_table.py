"""Print the bad-input table of docs/reliability.md from the messages the cases actually get.

    .venv/bin/python benchmarks/reliability_table.py > /tmp/table.md

Runs every case of ``tests/test_reliability.py::BAD_INPUTS`` (CLI cases through
``topopt_gran.cli.app.main``, API cases through the function) in a temporary
directory and prints one markdown row per case: what was tried, the exit
status (2 = refused with a message; API cases: 2 = ``InputError`` raised) and
the message (temporary paths shortened to ``$TMP``).
"""
from __future__ import annotations

import importlib.util
import os
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def load_cases():
    spec = importlib.util.spec_from_file_location("test_reliability", ROOT / "tests" / "test_reliability.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def shell(argv) -> str:
    return "topopt-gran " + " ".join(a if " " not in a else repr(a) for a in argv)


def main() -> int:
    os.environ.setdefault("MPLBACKEND", "Agg")
    mod = load_cases()
    with tempfile.TemporaryDirectory() as d:
        tmp = Path(os.path.realpath(d))
        subs = mod.make_fixtures(tmp)
        print("| bad input | tried | exit | message |")
        print("|---|---|---|---|")
        for case in mod.BAD_INPUTS:
            name, what, spec, _ = case
            rc, msg = mod.run_case(case, subs)
            msg = msg.strip().replace(str(tmp), "$TMP").replace("topopt-gran: error: ", "")
            tried = f"`{spec.__name__}()` (API)" if callable(spec) else \
                f"`{shell([a.format(**subs) for a in spec]).replace(str(tmp), '$TMP')}`"
            msg = msg or "(accepted: runs, nothing on stderr)"
            print(f"| {what} | {tried} | {rc} | {msg.replace('|', '&#124;')} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
