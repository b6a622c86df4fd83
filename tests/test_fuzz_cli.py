"""A generated bad-input suite over the command line (hypothesis).

For every command, argument vectors are drawn from the command's own grammar (its argparse
options, read from ``shoal.cli.build_parser()``, and ``key=value`` fields): one option or
field gets a value from a typed bad strategy (non-finite, huge, negative and malformed
numbers; empty, very long and ``..`` strings; files where folders are expected and the
reverse; unknown names and keys), the rest a valid, cheap base command. The property: the
command exits 2 with exactly one ``shoal: error:`` line that names the option, the key or the
value, no traceback, and nothing in the workspace changed. The work each command would do
once its input passed (training, evaluation, the bench, the deploy loops) is replaced by a
stub that records the acceptance: a bad input that reaches it fails the test.

``make test`` runs a bounded, derandomized profile (``SHOAL_FUZZ=ci``, seconds);
``make fuzz`` the long one (``SHOAL_FUZZ=long``).
"""

from __future__ import annotations

import argparse
import hashlib
import os
from pathlib import Path
from unittest import mock

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import shoal.cli as cli
from shoal.config import load_experiment
from shoal.train.runner import Runner

settings.register_profile(
    "ci", max_examples=80, derandomize=True, deadline=None,
    suppress_health_check=[HealthCheck.too_slow],
)  # fmt: skip
settings.register_profile(
    "long", max_examples=3000, deadline=None, suppress_health_check=[HealthCheck.too_slow]
)
PROFILE = os.environ.get("SHOAL_FUZZ", "ci")

TINY = {
    "scenario_overrides": {"actions": "discrete", "max_steps": 15},
    "train": {"num_envs": 4, "eval_every": 8, "eval_episodes": 4, "total_episodes": 1000},
    "algo": {"params": {"hidden": 16, "heads": 2, "warmup_steps": 48, "batch_size": 32}},
}

# a valid, cheap base command per command ({ws} and {run} filled in); the work is stubbed
BASE = {
    "train": "train p2_mhsa --out {ws}/new_run",
    "eval": "eval {run}",
    "render": "render {run} --out {ws}/render_out",
    "simulate": "simulate --out {ws}/sim_out",
    "calibrate": "calibrate --out {ws}/cal.md",
    "fit-dynamics": "fit-dynamics --data {ws}/good.csv --out {ws}/w.pt",
    "selfplay": "selfplay p2_mhsa --out {ws}/sp_out",
    "crossplay": "crossplay --pursuers voronoi --evaders flee --out {ws}/xp_out",
    "exploit": "exploit voronoi --out {ws}/ex_out",
    "bench": "bench --suite p2-table --budget quick --out {ws}/bench_out",
    "export": "export {run} --out {ws}/export_out",
    "virtual-robot": "virtual-robot --robots 4 --serial pty --poses udp://127.0.0.1:9",
    "dry-run": "dry-run --policy {run}",
}
# the work a command does once its input passed (names in shoal.cli)
WORK = (
    "run_bench", "run_calibration", "run_deploy", "run_dry_run", "run_virtual_robots",
    "export_run", "run_episodes", "export_actor", "fit_dynamics", "selfplay", "crossplay",
    "exploit_seeds", "animate_episode", "plot_trajectory",
)  # fmt: skip
OUTPUTS = {"--out", "--json", "--report", "--plot", "--log", "--result", "--ready", "--workdir"}
FOLDER_OUTPUTS = {  # (command, option) whose target is a folder
    ("train", "--out"), ("render", "--out"), ("simulate", "--out"), ("selfplay", "--out"),
    ("crossplay", "--out"), ("exploit", "--out"), ("bench", "--out"), ("export", "--out"),
    ("dry-run", "--workdir"),
}  # fmt: skip
# options whose value is free text or a selection the command reads as such (not drawn)
FREE = {"--address", "--methods", "--serial", "--poses", "--estop", "--ids", "--resume"}
LONG = "n" * 300

INT_BAD = ["-1", "abc", "", "1.5", "nan", "9" * 30, "0x10", "1e3"]
FLOAT_BAD = ["nan", "inf", "-inf", "-1", "abc", "", "1e400"]
NAME_BAD = ["nope", "", LONG, "../../nope"]
OVERRIDE_BAD = [
    "nope_key=1", "max_steps=-1", "max_steps=.inf", "max_steps=abc", "n_pursuers=0",
    "dt=nan", "train.num_envs=0", "seed=-3", "=1", "novalue", "train.nope=1",
]  # fmt: skip


class Accepted(BaseException):  # noqa: N818 - not an error: the input passed validation
    """The command reached its work: its input was accepted."""


def _accept(*_a, **_k):
    raise Accepted


@pytest.fixture(scope="module")
def ws(tmp_path_factory):
    root = tmp_path_factory.mktemp("fuzz")
    rows = [f"{0.5 + 0.1 * i},{-30 + 10 * j},0.1,0.0" for i in range(3) for j in range(3)]
    (root / "good.csv").write_text("f_hz,b_deg,v,omega\n" + "\n".join(rows) + "\n")
    (root / "afile").write_text("keep me\n")
    (root / "adir").mkdir()
    run = root / "run"
    Runner(load_experiment(None, TINY), run, progress=False).run(max_iterations=3)
    return root


def _commands() -> dict[str, list[argparse.Action]]:
    parser = cli.build_parser()
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    return {
        name: [a for a in sp._actions if not isinstance(a, argparse._HelpAction)]
        for name, sp in sub.choices.items()
        if name in BASE
    }


COMMANDS = _commands()


def _bad_values(command: str, action: argparse.Action, ws: Path) -> list[str]:
    opt = action.option_strings[0] if action.option_strings else action.dest
    if action.nargs == 0 or opt in FREE:
        return []
    if action.choices:
        return ["nope", ""]
    if action.type is float:
        return FLOAT_BAD
    if action.type is int or getattr(action.type, "__name__", "") == "_seed":
        return INT_BAD
    if opt in OUTPUTS:
        wrong = str(ws / ("afile" if (command, opt) in FOLDER_OUTPUTS else "adir"))
        return [wrong, str(ws / LONG), str(Path(cli.__file__).parent / "nope_out")]
    if action.dest == "overrides":
        return OVERRIDE_BAD
    return NAME_BAD


def _snapshot(root: Path) -> dict[str, str | None]:
    return {
        str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
        if p.is_file()
        else None
        for p in sorted(root.rglob("*"))
        if p.name != ".lock"
    }


@st.composite
def bad_command(draw, ws: Path):
    command = draw(st.sampled_from(sorted(COMMANDS)))
    cases = [
        (a, v) for a in COMMANDS[command] for v in _bad_values(command, a, ws)
    ]  # fmt: skip
    action, value = draw(st.sampled_from(cases))
    base = BASE[command].format(ws=ws, run=ws / "run").split()
    opt = action.option_strings[0] if action.option_strings else None
    if opt is None:  # a positional: the override list, or the command's first argument
        if action.dest == "overrides":
            return command, [*base, value], value, value.split("=")[0] or value
        return command, [base[0], value, *base[2:]], value, value
    if opt in base:  # replace the base's own value of this option
        k = base.index(opt)
        argv = [*base[:k], opt, value, *base[k + 2 :]]
    else:
        argv = [*base, opt, value]
    return command, argv, value, opt


@pytest.mark.slow
def test_generated_bad_input_is_one_clear_line_and_writes_nothing(ws, capsys):
    @settings(settings.get_profile(PROFILE))
    @given(bad_command(ws))
    def check(case):
        command, argv, value, names = case
        before = _snapshot(ws)
        patches = {name: _accept for name in WORK if hasattr(cli, name)}
        with mock.patch.multiple(cli, **patches), mock.patch.object(Runner, "run", _accept):
            try:
                rc = cli.main(argv)
            except Accepted:
                raise AssertionError(f"accepted: shoal {' '.join(argv)}") from None
            except SystemExit as exc:  # argparse's own errors
                rc = exc.code
        out, err = capsys.readouterr()
        assert rc == 2, f"shoal {' '.join(argv)}: exit {rc}\n{out}\n{err}"
        lines = err.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith("shoal: error: "), err
        assert "Traceback" not in err
        # the option, the key (or its section: scenario commands refuse ``train.*`` whole),
        # or the value
        mentioned = [n for n in (names, names.split(".")[0], value) if n and n in lines[0]]
        assert mentioned or value == "", f"shoal {' '.join(argv)}: {lines[0]}"
        assert _snapshot(ws) == before, f"shoal {' '.join(argv)} changed the workspace"

    check()
