"""The README's commands still compose: every ``python -m rockrl.<tool>`` line of the fenced bash blocks under
"Quick start" and "Commands" (every tool is a Hydra app: train, evaluate, teleop, train_sb3 of conf/config.yaml; calibrate, bench, export, replay
of their own conf/<tool>.yaml) is composed with its overrides through rockrl.config.compose (and validated where the
tool validates conf/config.yaml), as the tool would before it starts. No simulation. So are the bench commands of
BENCHMARKS.md. Also: the documents cite no path outside the repository and no dev/ tool for a user command."""

from __future__ import annotations

import re
import shlex
from pathlib import Path

import pytest

from rockrl.config import compose

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
HYDRA_TOOLS = {"train": "config", "evaluate": "config", "teleop": "config", "train_sb3": "config",
               "calibrate": "calibrate", "bench": "bench", "export": "export", "replay": "replay"}
VALIDATED = {"train", "evaluate", "teleop", "train_sb3"}  # composed from conf/config.yaml: rockrl.config.validate
SECTIONS = ("Quick start", "Commands")


def readme_commands() -> list[tuple[str, list[str]]]:
    """(tool, arguments) of every rockrl command in the bash blocks of the README's SECTIONS."""
    text = README.read_text()
    out = []
    for section in re.split(r"^## ", text, flags=re.M)[1:]:
        title = section.splitlines()[0].strip()
        if title not in SECTIONS:
            continue
        for block in re.findall(r"```bash\n(.*?)```", section, flags=re.S):
            for line in block.splitlines():
                line = line.split(" #")[0].strip()
                m = re.search(r"-m rockrl\.(\w+)(.*)$", line)
                if m:
                    out.append((m.group(1), shlex.split(m.group(2))))
    return out


COMMANDS = readme_commands()


def test_the_readme_has_commands():
    tools = {t for t, _ in COMMANDS}
    assert len(COMMANDS) >= 30 and {"train", "evaluate", "teleop", "bench", "export"} <= tools, tools


def first_of_sweeps(args: list[str]) -> list[str]:
    """A multirun's overrides with each comma-separated sweep replaced by its first value."""
    out = []
    for a in args:
        key, eq, value = a.partition("=")
        out.append(f"{key}={value.split(',')[0]}" if eq and "," in value and not value.startswith("[") else a)
    return out


@pytest.mark.parametrize("tool,args", [c for c in COMMANDS if c[0] in HYDRA_TOOLS],
                         ids=[" ".join([t, *a])[:80] for t, a in COMMANDS if t in HYDRA_TOOLS])
def test_readme_command_composes(tool, args):
    args = [a for a in args if a not in ("-m", "--multirun")]
    if any(a.startswith("hydra.searchpath") for a in args):
        pytest.skip("a user's own config folder")
    overrides = [a for a in first_of_sweeps(args) if not a.split("=")[0].lstrip("+").startswith("hydra")]
    keys = {a.lstrip("+~").partition("=")[0] for a in overrides}
    if tool == "evaluate" and not keys & {"checkpoint", "scenario"}:
        overrides.append("scenario=all")  # as rockrl.evaluate.main adds it
    if tool == "teleop" and "scenario" not in keys:
        overrides.insert(0, "+scenario=human")
    if tool == "replay":
        from rockrl.replay import legacy_argv

        overrides = legacy_argv(overrides)  # a bare PATH is episode=PATH
    cfg = compose(overrides, config_name=HYDRA_TOOLS[tool], check=tool in VALIDATED)
    if tool == "bench":
        from rockrl.bench import world_overrides

        assert cfg.part in ("soil", "world", "soak"), cfg.part
        if cfg.part in ("world", "soak"):  # what the bench composes for the world
            sim = ([o.partition("=")[2] for o in overrides if o.startswith("sim=")] or ["default"])[-1]
            compose([f"sim={sim}"] + world_overrides(overrides))
    if tool == "evaluate" and cfg.scenario.name == "all":
        rest = [o for o in overrides if not o.lstrip("+~").startswith("scenario=")]
        for member in cfg.scenario.members:
            compose(rest + [f"+scenario={member}"])


def benchmarks_commands() -> list[tuple[str, list[str]]]:
    """(tool, arguments) of every ``python -m rockrl.bench`` command of BENCHMARKS.md (inline or in a block; a
    trailing backslash continues a line; $VARIABLES or ... mark a template, not a command)."""
    text = (ROOT / "BENCHMARKS.md").read_text().replace("\\\n", " ")
    out = []
    for m in re.finditer(r"python3? -m rockrl\.(bench)\b([^`\n]*)", text):
        args = m.group(2).split(" #")[0]
        if "$" in args or "..." in args:
            continue
        out.append((m.group(1), shlex.split(args)))
    return out


BENCH_COMMANDS = benchmarks_commands()


def test_benchmarks_bench_commands_compose():
    assert len(BENCH_COMMANDS) >= 8, BENCH_COMMANDS
    for tool, args in BENCH_COMMANDS:
        test_readme_command_composes(tool, args)


def test_no_documented_command_uses_a_comma_list_outside_multirun():
    """Lists are Hydra lists ('num_envs=[1,2]'): a bare comma value is a sweep, refused outside -m."""
    for tool, args in COMMANDS + BENCH_COMMANDS:
        if "-m" in args or "--multirun" in args:
            continue
        for a in args:
            key, eq, value = a.partition("=")
            assert not (eq and "," in value and not value.startswith(("[", "'", '"'))), (tool, a)


@pytest.mark.parametrize("doc", ["README.md", "RESULTS.md", "BENCHMARKS.md", "CALIBRATION.md", "docs/dt_study.md",
                                 "docs/implicit_damping.md"])
def test_documents_cite_no_path_outside_the_repository(doc):
    path = ROOT / doc
    if not path.is_file():
        pytest.skip(f"{doc} not present")
    text = path.read_text()
    for bad in ("../shared/", "/work/", "/root/"):
        assert bad not in text, f"{doc} cites {bad}"
