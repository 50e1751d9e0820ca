"""README.md's code runs as written: every ``python`` block, top to bottom, in a fresh folder.

The blocks run in one Python session (later blocks use the names of earlier ones, as a reader
pasting them into one interpreter would). The ``bash`` blocks that run a LeRobot command
(``lerobot-train``, ``lerobot-eval``) run at their place in the README, so that the Python
blocks after them find the checkpoint they load. Other shell blocks (``make``, ``pip``) are not
run.

``README_SMOKE`` (default ``1``) appends smaller sizes to the LeRobot commands (``--steps``,
``--eval.n_episodes``; LeRobot's parser takes the last value of a repeated flag);
``README_SMOKE=0`` runs them exactly as written (a few minutes on 2 CPU cores).
"""

from __future__ import annotations

import os
import re
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

README = Path(__file__).resolve().parents[1] / "README.md"
REPO_ROOT = README.parent
SMOKE = os.environ.get("README_SMOKE", "1") != "0"
SMOKE_FLAGS = {
    "lerobot-train": ["--steps=10", "--save_freq=10", "--log_freq=5"],
    "lerobot-eval": ["--eval.n_episodes=2", "--eval.batch_size=2"],
}
DISCOVER = "--env.discover_packages_path=torch_eioc.integrations.lerobot"
_FENCE = re.compile(r"^```(\w*)[^\n]*\n(.*?)^```\s*$", re.MULTILINE | re.DOTALL)


def readme_blocks(text: str) -> list[tuple[str, str]]:
    """``(language, code)`` of every fenced block of ``text``, in order."""
    return [(m.group(1), m.group(2)) for m in _FENCE.finditer(text)]


def _lerobot_command(code: str) -> str | None:
    """The LeRobot script a shell block runs (``lerobot-train``, ...), or ``None``.

    Only a block whose command (after ``VAR=value`` assignments) is a ``lerobot-*`` script.
    """
    words = code.split()
    while words and re.fullmatch(r"[A-Za-z_][A-Za-z0-9_]*=\S*", words[0]):
        words.pop(0)
    return words[0] if words and re.fullmatch(r"lerobot-\w+", words[0]) else None


def _plugin_installed() -> bool:
    import importlib.metadata

    try:
        importlib.metadata.distribution("lerobot_policy_eioc")
    except importlib.metadata.PackageNotFoundError:
        return False
    return True


def _session(blocks: list[tuple[str, str]]) -> str:
    """A script that runs the Python blocks and the LeRobot commands in order."""
    bin_dir = Path(sys.executable).parent
    extra = [] if _plugin_installed() else [DISCOVER]
    lines = [
        "import subprocess, sys, time",
        "__readme_ns = {'__name__': '__main__'}",
        "__t0 = time.perf_counter()",
    ]
    for i, (lang, code) in enumerate(blocks):
        if lang == "python":
            lines.append(
                f"print(f'--- README block {i} (python) at {{time.perf_counter() - __t0:.1f}} s',"
                " flush=True)"
            )
            lines.append(f"exec(compile({code!r}, 'README.md block {i}', 'exec'), __readme_ns)")
        elif lang in ("bash", "sh", "console") and (name := _lerobot_command(code)):
            command = code.replace("\\\n", " ").strip()
            command = command.replace(name, str(bin_dir / name), 1)
            flags = [*(SMOKE_FLAGS.get(name, []) if SMOKE else []), *extra]
            command = " ".join([command, *flags])
            lines.append(
                f"print(f'--- README block {i} at {{time.perf_counter() - __t0:.1f}} s:', "
                f"{command!r}, flush=True)"
            )
            lines.append(f"subprocess.run({command!r}, shell=True, check=True)")
    lines.append("print(f'--- end at {time.perf_counter() - __t0:.1f} s', flush=True)")
    return "\n".join(lines) + "\n"


def test_fence_parser():
    text = textwrap.dedent(
        """\
        ```python
        a = 1
        ```

        ```bash
        lerobot-train --x=1 \\
          --y=2
        ```
        ```
        output
        ```
        """
    )
    blocks = readme_blocks(text)
    assert [lang for lang, _ in blocks] == ["python", "bash", ""]
    assert blocks[0][1] == "a = 1\n" and _lerobot_command(blocks[1][1]) == "lerobot-train"
    assert _lerobot_command("HF_HUB_OFFLINE=1 lerobot-eval --x") == "lerobot-eval"
    assert _lerobot_command("accelerate launch -m x  # like lerobot-train") is None
    script = _session(blocks)
    assert "a = 1" in script and "--steps=10" in script and "output" not in script


def test_readme_runs_top_to_bottom(tmp_path):
    blocks = readme_blocks(README.read_text())
    assert sum(lang == "python" for lang, _ in blocks) >= 4
    script = tmp_path / "readme_session.py"
    script.write_text(_session(blocks))
    work = tmp_path / "fresh"
    work.mkdir()
    env = {
        **os.environ,
        "PYTHONPATH": os.pathsep.join(
            [str(REPO_ROOT), str(REPO_ROOT / "plugins" / "lerobot_policy_eioc")]
            + ([os.environ["PYTHONPATH"]] if os.environ.get("PYTHONPATH") else [])
        ),
        "HF_HUB_OFFLINE": "1",
        "OMP_NUM_THREADS": "1",
        "WANDB_MODE": "disabled",
        "MPLBACKEND": "Agg",
    }
    proc = subprocess.run(
        [sys.executable, str(script)],
        cwd=work,
        env=env,
        capture_output=True,
        text=True,
        timeout=900,
    )
    if proc.returncode != 0:
        pytest.fail(f"README session failed:\n{proc.stdout[-4000:]}\n{proc.stderr[-8000:]}")
    assert "Traceback" not in proc.stderr, proc.stderr[-4000:]
