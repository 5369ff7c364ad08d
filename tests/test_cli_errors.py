"""Every subcommand answers bad input with one line on stderr that names what was wrong,
never with a traceback, and exits non-zero (issue 17).

Each case runs ``proxgate`` as a user would (a process of its own); the expected words are
the offending value or option, written here from the command line, not from the code.
"""

from __future__ import annotations

import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent
README = str(REPO / "README.md")

# (argv, words that the one error line must contain)
CASES: list[tuple[list[str], list[str]]] = [
    (["gateway", "--can", "bogus:x"], ["--can", "bogus:x", "socketcan", "virtual"]),
    (["gateway", "--can", "vcan0"], ["--can", "vcan0"]),
    (["gateway", "--config", "/nonexistent.yaml"], ["/nonexistent.yaml"]),
    (["gateway", "--router", "tcp/127.0.0.1:99999"], ["--router", "99999"]),
    (["firmware-sim", "--can", "bogus:x"], ["--can", "bogus:x", "socketcan"]),
    (["firmware-sim", "--can", "virtual:x", "--timeline", "/nonexistent.yaml"],
     ["/nonexistent.yaml"]),
    (["firmware-sim", "--can", "virtual:x", "--timeline", README], ["README.md", "YAML"]),
    (["firmware-sim", "--can", "virtual:x", "--boards", "99"], ["--boards", "99"]),
    (["controller", "--algorithm", "nope"], ["--algorithm", "nope"]),
    (["controller", "--config", README], ["README.md"]),
    (["robot", "--backend", "nope"], ["--backend", "nope"]),
    (["robot", "--scenario", "nope"], ["--scenario", "nope"]),
    (["robot", "--backend", "ur-cb2", "--ur-port", "70000"], ["--ur-port", "70000"]),
    (["sim", "--speed", "-1"], ["--speed", "-1"]),
    (["sim", "--scenario", "nope"], ["--scenario", "nope"]),
    (["sim", "--scenario", README], ["README.md"]),
    (["sim", "--duration", "-3"], ["--duration", "-3"]),
    (["sim", "--realtime", "--can", "bogus:x"], ["--can", "bogus:x"]),
    (["sim", "--realtime", "--router", "tcp/127.0.0.1:1"], ["--router", "proxgate router"]),
    (["sim", "--firmware", "c"], ["--firmware", "--realtime"]),
    (["sim", "--rt-priority"], ["--rt-priority", "--realtime"]),
    (["monitor", "--router", "bogus"], ["--router", "bogus"]),
    (["monitor", "--interval", "0"], ["--interval"]),
    (["record", "--can", "bogus:x"], ["--can", "bogus:x"]),
    (["record", "--output", README], ["README.md", "exists"]),
    (["record", "--output", README + "/x.mcap"], ["README.md"]),
    (["replay", "/nonexistent.mcap"], ["/nonexistent.mcap"]),
    (["replay", README], ["README.md"]),
    (["calibrate", "--board", "99"], ["--board", "99"]),
    (["can-hub", "--config", "/nonexistent.yaml"], ["/nonexistent.yaml"]),
    (["router", "--listen", "tcp/127.0.0.1:99999"], ["--listen", "99999"]),
    (["router", "--listen", "bogus"], ["--listen", "bogus"]),
    (["nope"], ["nope"]),
]


def _run(argv: list[str]) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "proxgate.cli", *argv], capture_output=True,
                          text=True, timeout=120, stdin=subprocess.DEVNULL, cwd=REPO)


@pytest.fixture(scope="module")
def results() -> dict[str, subprocess.CompletedProcess[str]]:
    with ThreadPoolExecutor(max_workers=4) as ex:
        done = list(ex.map(_run, [argv for argv, _ in CASES]))
    return {" ".join(argv): r for (argv, _), r in zip(CASES, done, strict=True)}


@pytest.mark.parametrize("argv,words", CASES, ids=[" ".join(a) for a, _ in CASES])
def test_bad_input_is_one_line_not_a_traceback(results, argv: list[str],
                                               words: list[str]) -> None:
    r = results[" ".join(argv)]
    err = r.stderr.strip()
    assert "Traceback" not in err and "Traceback" not in r.stdout, err
    assert r.returncode != 0, (r.returncode, err)
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert lines, "no error message"
    last = lines[-1]
    assert last.startswith("proxgate"), last
    for w in words:
        assert w in last, f"{w!r} not in the error line: {last}"
    assert "pybullet build time" not in err + r.stdout
