"""`shoal bench` and shoal.report: the plan, the tables (synthetic records with known
figures), resumption and the Ray backend on tiny real cells."""

from __future__ import annotations

import contextlib
import csv
import json
import math
import os
import shutil
import signal
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor

import pytest

import shoal.bench as bench
import shoal.report as bench_report
from shoal.bench import (
    FULL,
    P2_EVADERS,
    QUICK,
    QUICK_POOL,
    BenchError,
    Budget,
    cell_dir,
    plan,
    run_bench,
    table_evaders,
)
from shoal.cli import main
from shoal.config import load_experiment, load_scenario
from shoal.logs import read_metrics
from shoal.report import P2_REPORTED, RESULT_FIELDS, marl_eval_data, t_interval, write_outputs
from shoal.train.runner import Runner
from shoal.train.selfplay import Interrupted

# real cells in seconds: 24 episodes of 30 steps, a wide capture radius so that some
# episodes end in a capture, learners small enough to update within the budget
TINY = Budget(
    "tiny",
    {
        "p2": {
            "train.total_episodes": 24,
            "train.num_envs": 4,
            "train.eval_every": 8,
            "train.eval_episodes": 8,
            "train.curriculum": False,
            "eval.episodes": 8,
            "train.time_limit_s": None,
            "scenario_overrides.max_steps": 30,
            "scenario_overrides.capture_radius": 0.8,
        },
        "p2_mhsa": {
            "algo.params.warmup_steps": 32,
            "algo.params.batch_size": 16,
            "algo.params.buffer_size": 2000,
            "algo.params.hidden": 16,
        },
        "p2_mappo": {"algo.params.rollout_steps": 8, "algo.params.hidden": 16},
    },
)
TWO = ["MARL-MHSA", "MAPPO"]
TINY_ATTACK = Budget("tiny", TINY.overrides, attack_steps=1500, attack_episodes=8)


# -- the plan --------------------------------------------------------------------------------


def test_p2_table_plan_follows_p2s_protocol():
    cells = plan("p2-table", seeds=2, budget=QUICK)
    learned = [c for c in cells if c.kind == "learned"]
    assert [c.key for c in cells[:2]] == ["mhsa-s0", "mhsa-s1"]
    assert {c.method for c in learned} == {
        "MARL-MHSA",
        "MARL-MHSA (P2)",
        "MARL-MHSA (co-trained)",
        "AC",
        "MAPPO",
        "QMIX",
        "COMA",
        "MADDPG",
    }
    assert {c.team for c in cells if c.kind == "scripted"} == {"voronoi", "pronav"}
    for c in learned:  # the quick budget: a small fixed pool, to check the plumbing fast
        cfg = load_experiment(c.config, c.overrides)
        assert cfg.evader == list(QUICK_POOL), c.key
        assert cfg.train.opponent_sampling == "pfsp", c.key  # drawn as the flagship draws
        assert cfg.train.pfsp_floor == load_experiment("p2_mhsa").train.pfsp_floor == 0.1
        assert cfg.eval.evaders == list(P2_EVADERS)
        assert cfg.scenario_overrides["actions"] == "discrete"
        flagship = load_experiment("p2_mhsa")  # the same reward as the flagship's
        assert (
            load_scenario(cfg.scenario, cfg.scenario_overrides).reward.distance_term
            == load_scenario(flagship.scenario, flagship.scenario_overrides).reward.distance_term
        )
        assert cfg.train.total_episodes == 300 and cfg.train.time_limit_s is None
    assert all(c.evaders == P2_EVADERS and c.n_pursuers == 3 for c in cells)
    # the full budget: every learned cell trains as many episodes as the flagship, untimed;
    # the co-trained recipe its own (it meets the pool in the other half of its episodes)
    episodes = load_experiment("p2_mhsa").train.total_episodes
    pool = load_experiment("p2_mhsa").evader  # the flagship config's pool, read, not copied
    cotrain = load_experiment("p2_mhsa_cotrain").train
    for c in plan("p2-table", seeds=1, budget=FULL):
        if c.kind == "learned":
            cfg = load_experiment(c.config, c.overrides)
            assert cfg.evader == pool, c.key
            live = c.config == "p2_mhsa_cotrain"
            assert cfg.train.total_episodes == (cotrain.total_episodes if live else episodes)
            assert cfg.train.live_opponent == (cotrain.live_opponent if live else None), c.key
            assert cfg.train.time_limit_s is None, c.key
    assert cotrain.total_episodes * (1 - cotrain.live_share) == episodes


def test_full_table_meets_every_shipped_and_held_out_evader(tmp_path, monkeypatch):
    shipped = load_experiment("p2_mhsa").eval.evaders
    full = table_evaders("p2-table", FULL)
    assert full[:3] == P2_EVADERS and set(full) == set(P2_EVADERS) | set(shipped)
    assert table_evaders("p2-table", QUICK) == P2_EVADERS  # minutes: P2's three only
    assert table_evaders("scaling", FULL) == P2_EVADERS
    folder = tmp_path / "heldout"
    folder.mkdir()
    with pytest.raises(BenchError, match="not a folder of evader actor files"):
        table_evaders("p2-table", FULL, folder)
    for name in ("b.pt", "a.pt", "notes.txt"):
        (folder / name).write_bytes(b"")
    got = table_evaders("p2-table", QUICK, folder)
    assert got == (*P2_EVADERS, str(folder.resolve() / "a.pt"), str(folder.resolve() / "b.pt"))
    cells = plan("p2-table", 1, QUICK, methods=["MAPPO", "voronoi"], heldout=folder)
    assert all(c.evaders == got for c in cells)
    assert load_experiment(cells[0].config, cells[0].overrides).eval.evaders == list(got)
    # under the working directory, either spelling of the folder plans the same cells
    monkeypatch.chdir(tmp_path)
    for spelling in ("heldout", "./heldout", folder, str(folder.resolve()) + "/"):
        assert table_evaders("p2-table", QUICK, spelling)[3:] == ("heldout/a.pt", "heldout/b.pt")


def test_every_evader_table_has_a_row_per_evader_and_the_worst(tmp_path):
    rates = {"adversarial": 0.9, "sampling": 1.0, "flee": 1.0, "x/held.pt": 0.4}
    recs = [
        _record("MARL-MHSA", s, "p2_mhsa", {**rates, "x/held.pt": 0.4 + 0.1 * s}) for s in range(3)
    ]
    write_outputs(tmp_path, "p2-table", QUICK, recs)
    report = (tmp_path / "report.md").read_text()
    assert "| held-out held | 50.0 [" in report
    # each seed's worst evader is the held-out one: 40, 50, 60 %
    assert "| **the worst of them (per seed)** | 50.0 [" in report


def test_scaling_and_p1_plans():
    cells = plan("scaling", seeds=1, budget=QUICK)
    assert sorted({(c.method, c.n_pursuers) for c in cells}) == sorted(
        (m, n) for m in ("MARL-MHSA", "AC", "MAPPO", "MADDPG") for n in (3, 5, 8)
    )
    assert "mhsa-n8-s0" in {c.key for c in cells}
    p1 = plan("p1-scripted", seeds=1, budget=QUICK)
    assert {c.method for c in p1} == {
        "MADDPG", "MAPPO", "random", "pure-pursuit", "pronav", "voronoi", "encircle",
    }  # fmt: skip
    assert all(c.evaders == ("stationary", "random", "flee", "sampling") for c in p1)
    assert {c.config for c in p1 if c.config} == {"p1_maddpg", "p1_mappo"}


def test_scaling_shares_the_tables_cells_at_its_team_size():
    # at the flagship's 3 pursuers a scaling cell is the p2-table's cell: the same training
    # in the same run folder, read against the scaling suite's own evaders
    heldout = "benchmarks/heldout_evaders"
    table = {c.key: c for c in plan("p2-table", 2, FULL, heldout=heldout)}
    cells = plan("scaling", 2, FULL, heldout=heldout)
    shared = [c for c in cells if c.trains_in]
    assert sorted(c.key for c in shared) == sorted(
        f"{m}-n3-s{s}" for m in ("mhsa", "ac", "mappo", "maddpg") for s in (0, 1)
    )
    for c in shared:
        twin = table[c.trains_in.removeprefix("p2-table/")]
        assert (c.suite, c.n_pursuers, c.seed) == ("scaling", 3, twin.seed)
        assert (c.config, c.overrides) == (twin.config, twin.overrides)
        assert c.evaders == table_evaders("scaling", FULL, heldout)
        assert set(c.evaders) < set(twin.evaders)
        assert bench.run_dir("/r", c) == cell_dir("/r", twin) != cell_dir("/r", c)
    others = [c for c in cells if not c.trains_in]
    assert {c.n_pursuers for c in others} == {5, 8}
    assert all(bench.run_dir("/r", c) == cell_dir("/r", c) for c in others)
    assert all(c.overrides["scenario_overrides.n_pursuers"] == c.n_pursuers for c in others)


def test_scaling_figure_has_a_point_per_method_and_size(tmp_path):
    recs = []
    for n, rates in ((3, (0.9, 1.0, 0.95)), (5, (0.5, 0.7, 0.6))):
        for seed, r in enumerate(rates):
            rec = _record("MARL-MHSA", seed, "p2_mhsa", dict.fromkeys(P2_EVADERS, r), n=n,
                          suite="scaling", conv=1000 * n + seed, steps=10.0 * n + seed)  # fmt: skip
            recs.append(rec)
    recs.append(_record("AC", 0, "p2_ac", dict.fromkeys(P2_EVADERS, 0.2), n=3, suite="scaling"))
    recs[0]["evaders"]["flee"]["success_rate"] = 0.1  # seed 0 at 3 pursuers: its worst evader
    success, worst, steps, conv = bench_report.scaling_panels(recs)
    assert worst[0] == "success rate vs the worst evader (per seed)"
    assert worst[1]["MARL-MHSA"][0]["value"] == pytest.approx((0.1 + 1.0 + 0.95) / 3)
    assert worst[1]["MARL-MHSA"][1]["value"] == pytest.approx(0.6)
    assert success[1]["MARL-MHSA"][0]["value"] == pytest.approx((0.9 + 1.0 + 0.95) / 3)
    assert [r["n_pursuers"] for r in success[1]["MARL-MHSA"]] == [3, 5]
    mean, lo, hi = t_interval([0.5, 0.7, 0.6])
    five = success[1]["MARL-MHSA"][1]
    assert (five["value"], five["value_lo"], five["value_hi"]) == (mean, lo, hi)
    assert success[1]["AC"] == [{"n_pursuers": 3, "value": 0.2, "value_lo": None, "value_hi": None}]
    three = success[1]["MARL-MHSA"][0]  # 0.9, 1.0, 0.95: the t-interval passes 1, clipped
    assert t_interval([0.9, 1.0, 0.95])[2] > 1.0 and three["value_hi"] == 1.0
    assert three["value_lo"] == pytest.approx(t_interval([0.9, 1.0, 0.95])[1])
    assert conv[1]["MARL-MHSA"][0]["value"] == pytest.approx(3001.0)
    assert steps[0] == "mean success steps vs adversarial"
    assert [r["value"] for r in steps[1]["MARL-MHSA"]] == [pytest.approx(31.0), pytest.approx(51.0)]
    (tmp_path / "learning_curves_n8.png").write_bytes(b"")  # an earlier report's size
    paths = write_outputs(tmp_path, "scaling", QUICK, recs)
    assert (tmp_path / "scaling.png").stat().st_size > 0 and "scaling.png" in paths
    assert not (tmp_path / "learning_curves_n8.png").exists()
    assert "![against team size](scaling.png)" in (tmp_path / "report.md").read_text()


def test_plan_refuses_bad_input():
    with pytest.raises(BenchError, match="not in suite scaling"):
        plan("scaling", methods=["QMIX"])
    with pytest.raises(BenchError, match="--seeds"):
        plan("p2-table", seeds=0)
    assert [c.method for c in plan("p2-table", 1, QUICK, methods=["mappo", "voronoi"])] == [
        "MAPPO",
        "voronoi",
    ]


# -- statistics and outputs, on records with known figures -------------------------------------


def test_t_interval_matches_students_t():
    mean, lo, hi = t_interval([0.5, 0.6, 0.7])
    half = 4.302652729911275 * 0.1 / math.sqrt(3)  # t(0.975, 2) * sd / sqrt(n)
    assert mean == pytest.approx(0.6)
    assert (lo, hi) == (pytest.approx(0.6 - half), pytest.approx(0.6 + half))
    assert t_interval([0.4]) == (0.4, None, None)


def _record(method, seed, config, rates, steps=20.0, conv=1000, suite="p2-table", dt=0.5, n=3):
    evaders = list(rates)
    curve = [
        {"episodes": 250.0 * (k + 1) + seed, "env_steps": 8000.0 * (k + 1), "success_rate": r}
        for k, r in enumerate([0.1, 0.3, 0.5])
    ]
    return {
        "cell": {
            "suite": suite,
            "method": method,
            "seed": seed,
            "key": f"{method}-s{seed}",
            "n_pursuers": n,
            "evaders": evaders,
            "config": config,
            "overrides": {"evader": {"flee": 1.0}} if config else {},
            "team": None if config else method,
            "scenario": "p2",
            "scenario_overrides": {},
            "episodes": 200,
        },
        "evaders": {
            ev: {
                "episodes": 200,
                "success_rate": r,
                "success_rate_ci": [max(0.0, r - 0.05), min(1.0, r + 0.05)],
                "mean_success_steps": steps,
                "mean_capture_time_s": steps * dt,
                "successes": int(200 * r),
            }
            for ev, r in rates.items()
        },
        "episodes_to_convergence": conv if config else None,
        "train_episodes": 5000 if config else 0,
        "train_wall_s": 100.0 + seed if config else 0.0,
        "curve": curve if config else [],
    }


def _p2_records():
    recs = []
    for seed, (ours, base) in enumerate([(0.5, 0.05), (0.6, 0.1), (0.7, 0.15)]):
        recs.append(_record("MARL-MHSA", seed, "p2_mhsa", dict.fromkeys(P2_EVADERS, ours)))
        recs.append(_record("MAPPO", seed, "p2_mappo", dict.fromkeys(P2_EVADERS, base)))
        recs.append(_record("voronoi", seed, None, dict.fromkeys(P2_EVADERS, 1.0)))
    return recs


def test_outputs_columns_report_and_claim(tmp_path):
    paths = write_outputs(tmp_path, "p2-table", QUICK, _p2_records())
    with open(paths["results.csv"]) as fh:
        rows = list(csv.DictReader(fh))
    assert list(rows[0]) == RESULT_FIELDS and len(rows) == 9 * 3
    first = rows[0]
    assert (first["method"], first["seed"], first["evader"], first["budget"]) == (
        "MARL-MHSA",
        "0",
        "adversarial",
        "quick",
    )
    assert float(first["success_lo"]) <= float(first["success"]) <= float(first["success_hi"])
    assert "wall" not in ",".join(rows[0])  # results.csv is reproducible: no wall-clock
    with open(paths["timings.csv"]) as fh:
        assert [r["train_wall_s"] for r in csv.DictReader(fh)][:2] == ["100.0", "100.0"]
    report = (tmp_path / "report.md").read_text()
    assert "QUICK budget" in report and "from P2's simulator" in report
    half = 100 * 4.302652729911275 * 0.1 / math.sqrt(3)
    assert f"| MARL-MHSA | 3 | 60.0 [{60 - half:.1f}, {60 + half:.1f}] |" in report
    ref = P2_REPORTED["MARL-MHSA"]
    assert f"| {ref[0]} | {ref[1]} | ~{ref[2]:,} |" in report
    # MAPPO 10 % [-2.4, 22.4] lies below MARL-MHSA's 60 % [35.2, 84.8]: the claim holds
    assert "MARL-MHSA: holds here" in report and "MAPPO" in report.split("holds here")[1]
    assert "t-interval" in report or "Student-t" in report
    assert (tmp_path / "learning_curves.png").stat().st_size > 0


def test_claim_not_testable_with_one_seed(tmp_path):
    recs = [r for r in _p2_records() if r["cell"]["seed"] == 0]
    write_outputs(tmp_path, "p2-table", QUICK, recs)
    assert "MARL-MHSA: not testable with one seed" in (tmp_path / "report.md").read_text()


def test_p1_report_gives_the_capture_time_reduction(tmp_path):
    ev = {"flee": 1.0, "sampling": 0.9}
    recs = [
        _record("MADDPG", 0, "p1_maddpg", ev, steps=7.0, suite="p1-scripted", dt=1.0, n=2),
        _record("voronoi", 0, None, ev, steps=10.0, suite="p1-scripted", dt=1.0, n=2),
    ]
    write_outputs(tmp_path, "p1-scripted", QUICK, recs)
    report = (tmp_path / "report.md").read_text()
    assert "| MADDPG | flee | +30.0 | +30.0 |" in report  # 1 - 7 / 10
    assert "+30.0 % (at least P1's 30 %" in report


def test_marl_eval_json_structure():
    data = marl_eval_data("p2-table", "quick", _p2_records())
    assert list(data) == ["shoal-p2-table-quick"]  # lower case: marl-eval looks names up so
    tasks = data["shoal-p2-table-quick"]
    assert sorted(tasks) == sorted(f"3v1-vs-{e}" for e in P2_EVADERS)
    algos = tasks["3v1-vs-adversarial"]
    assert sorted(algos) == ["mappo", "marl-mhsa"]  # scripted rows have no learning curve
    runs = algos["marl-mhsa"]
    assert sorted(runs) == ["run_0", "run_1", "run_2"]
    run = runs["run_1"]
    assert list(run) == ["step_0", "step_1", "step_2", "absolute_metrics"]
    assert run["step_2"] == {"step_count": 24000, "success_rate": [0.5]}
    assert run["absolute_metrics"] == {"success_rate": [0.6]}
    # marl-eval needs the same number of steps in every run
    lens = {len(r) for a in algos.values() for r in a.values()}
    assert lens == {4}
    json.dumps(data)


# -- real cells: skipped when finished, resumed after a kill, the same on Ray --------------------


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    out = tmp_path_factory.mktemp("bench") / "ref"
    res = run_bench("p2-table", out, 1, TINY, methods=TWO, progress=False, log=lambda s: None)
    assert res["ran"] == ["mhsa-s0", "mappo-s0"] and res["skipped"] == []
    return out


def _csv(out):
    return (out / "p2-table" / "results.csv").read_bytes()


def test_quick_plumbing_writes_every_output(reference):
    for name in ("results.csv", "timings.csv", "report.md", "learning_curves.png"):
        assert (reference / "p2-table" / name).stat().st_size > 0, name
    rows = list(csv.DictReader(_csv(reference).decode().splitlines()))
    assert [(r["method"], r["evader"]) for r in rows] == [(m, e) for m in TWO for e in P2_EVADERS]
    assert all(r["budget"] == "tiny" and int(r["train_episodes"]) >= 24 for r in rows)
    assert "TINY budget" in (reference / "p2-table" / "report.md").read_text()
    data = json.loads((reference / "p2-table" / "marl_eval.json").read_text())
    assert set(data["shoal-p2-table-tiny"]["3v1-vs-flee"]) == {"marl-mhsa", "mappo"}
    for cell in plan("p2-table", 1, TINY, methods=TWO):
        run = cell_dir(reference, cell)
        assert (run / "eval.json").is_file() and (run / "checkpoints" / "last.pt").is_file()


def test_finished_cells_are_skipped(reference):
    before = _csv(reference)
    stamps = {p: p.stat().st_mtime_ns for p in (reference / "cells").rglob("eval.json")}
    res = run_bench("p2-table", reference, 1, TINY, methods=TWO, progress=False, log=print)
    assert res["ran"] == [] and res["skipped"] == ["mhsa-s0", "mappo-s0"]
    assert _csv(reference) == before
    assert stamps == {p: p.stat().st_mtime_ns for p in stamps}
    # the same folder with another budget is refused, nothing is overwritten
    longer = {**TINY.overrides["p2"], "train.total_episodes": 32}
    other = Budget("tiny", {**TINY.overrides, "p2": longer})
    with pytest.raises(
        BenchError,
        match=r"other settings: its overrides.train.total_episodes is 24, this run's is 32",
    ):
        run_bench("p2-table", reference, 1, other, methods=TWO, progress=False, log=print)
    assert _csv(reference) == before


def test_a_suite_is_written_again_from_its_records_file_alone(reference, tmp_path, capsys):
    # the outputs' records.jsonl (what a committed table keeps): a new folder restored from
    # it writes the same tables bitwise, and a run from it trains nothing
    records = reference / "p2-table" / "records.jsonl"
    assert len(records.read_text().splitlines()) == 2
    out = tmp_path / "again"
    res = run_bench("p2-table", out, 1, TINY, methods=TWO, report_only=True, progress=False,
                    log=lambda s: None, restore=records)  # fmt: skip
    assert res["skipped"] == ["mhsa-s0", "mappo-s0"] and res["missing"] == []
    assert _csv(out) == _csv(reference)
    res = run_bench("p2-table", out, 1, TINY, methods=[*TWO, "voronoi"], progress=False,
                    log=lambda s: None, restore=records)  # fmt: skip
    assert res["ran"] == ["voronoi-s0"] and res["skipped"] == ["mhsa-s0", "mappo-s0"]
    assert not (cell_dir(out, plan("p2-table", 1, TINY, methods=TWO)[0]) / "checkpoints").exists()
    # records of another budget are refused, naming the setting; a foreign file in one line
    longer = Budget("tiny", {**TINY.overrides, "p2": {**TINY.overrides["p2"],
                                                      "train.total_episodes": 32}})  # fmt: skip
    with pytest.raises(BenchError, match=r"line 1\) holds a cell with other settings: its over"):
        run_bench("p2-table", tmp_path / "other", 1, longer, methods=TWO, progress=False,
                  log=lambda s: None, restore=records)  # fmt: skip
    # every line is checked before any is written; a file of another suite is refused
    mixed = tmp_path / "mixed.jsonl"
    mixed.write_text(records.read_text() + "not json\n")
    with pytest.raises(BenchError, match=r"line 3: not a cell record"):
        run_bench("p2-table", tmp_path / "mixed", 1, TINY, methods=TWO, progress=False,
                  log=lambda s: None, restore=mixed)  # fmt: skip
    assert not (tmp_path / "mixed").exists()
    with pytest.raises(BenchError, match=r"no record of suite scaling \(it holds p2-table\)"):
        run_bench("scaling", tmp_path / "s", 1, TINY, methods=["MARL-MHSA"], progress=False,
                  log=lambda s: None, restore=records)  # fmt: skip
    bad = tmp_path / "bad.jsonl"
    bad.write_text('{"cell": {"suite": "p2-table"}}\n')
    args = ["bench", "--suite", "p2-table", "--budget", "quick", "--seeds", "1", "--report-only"]
    assert main([*args, "--out", str(tmp_path / "x"), "--restore", str(bad)]) != 0
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and "line 1: not a cell record" in err


def test_a_record_from_before_a_new_cell_field_is_still_skipped(reference, tmp_path):
    # cell.json files written before the exploit fields existed lack them: still the same cell
    out = tmp_path / "old"
    shutil.copytree(reference, out)
    for path in (out / "cells" / "p2-table").glob("*/cell.json"):
        record = json.loads(path.read_text())
        for key in ("attack_seeds", "attack_steps", "attack_episodes"):
            del record["cell"][key]
        path.write_text(json.dumps(record))
    res = run_bench("p2-table", out, 1, TINY, methods=TWO, progress=False, log=lambda s: None)
    assert res["ran"] == [] and res["skipped"] == ["mhsa-s0", "mappo-s0"]


def test_a_killed_cell_resumes_from_its_checkpoint(reference, tmp_path):
    out = tmp_path / "resumed"
    mhsa, mappo = plan("p2-table", 1, TINY, methods=TWO)
    # one cell finished (copied), the other killed mid-training: a checkpoint, a stray
    # metrics row logged after it, the temp file of a checkpoint write cut short
    shutil.copytree(cell_dir(reference, mhsa), cell_dir(out, mhsa))
    run = cell_dir(out, mappo)
    cfg = load_experiment(mappo.config, mappo.overrides)
    Runner(cfg, run, progress=False).run(max_iterations=40)
    assert not (run / "eval.json").exists()
    rows = read_metrics(run)
    with (run / "metrics.csv").open("a") as fh:
        fh.write("99999,1,1,1,3,0.5,0.5,0.1,0.9,3.0,,,\n")
    (run / "checkpoints" / ".last.pt.x.tmp").write_bytes(b"half")
    res = run_bench("p2-table", out, 1, TINY, methods=TWO, progress=False, log=print)
    assert res["ran"] == ["mappo-s0"] and res["skipped"] == ["mhsa-s0"]
    assert _csv(out) == _csv(reference)  # bitwise: the resumed cell equals the uninterrupted one
    assert [r["episodes"] for r in read_metrics(run)][: len(rows)] == [r["episodes"] for r in rows]
    assert not list((run / "checkpoints").glob("*.tmp"))


def test_report_only_writes_the_finished_cells_and_names_the_rest(reference, tmp_path, capsys):
    out = tmp_path / "partial"
    shutil.copytree(reference, out)
    three = [*TWO, "QMIX"]
    res = run_bench("p2-table", out, 1, TINY, methods=three, report_only=True, progress=False,
                    log=lambda s: None)  # fmt: skip
    assert (res["ran"], res["skipped"], res["missing"]) == (
        [],
        ["mhsa-s0", "mappo-s0"],
        ["qmix-s0"],
    )
    assert not cell_dir(out, plan("p2-table", 1, TINY, methods=["QMIX"])[0]).exists()
    assert _csv(out) == _csv(reference)  # the finished cells' rows, bitwise
    report = (out / "p2-table" / "report.md").read_text()
    assert "**Partial**: 2 of 3 cells finished; not yet: qmix-s0 (" in report
    assert "Partial" not in (reference / "p2-table" / "report.md").read_text()
    # the scaling suite's 3-pursuer cell is the table's: read back, the others missing
    res = run_bench("scaling", out, 1, TINY, methods=["MARL-MHSA"], report_only=True,
                    progress=False, log=lambda s: None)  # fmt: skip
    assert (res["skipped"], res["missing"]) == (["mhsa-n3-s0"], ["mhsa-n5-s0", "mhsa-n8-s0"])
    assert not (out / "cells" / "scaling" / "mhsa-n5-s0").exists()
    rows = list(csv.DictReader((out / "scaling" / "results.csv").read_text().splitlines()))
    assert {r["n_pursuers"] for r in rows} == {"3"}
    # a shared run that cannot be read back is named with why (a one-line error, no traceback)
    broken = tmp_path / "broken"
    shutil.copytree(reference, broken)
    shutil.copytree(out / "cells" / "scaling", broken / "cells" / "scaling")
    (broken / "cells" / "scaling" / "mhsa-n3-s0" / "cell.json").unlink()
    (broken / "cells" / "p2-table" / "mhsa-s0" / "eval.json").write_text("{")
    with pytest.raises(BenchError, match=r"no finished scaling cell .*mhsa-n3-s0 \(unreadable: "):
        run_bench("scaling", broken, 1, TINY, methods=["MARL-MHSA"], report_only=True,
                  progress=False, log=lambda s: None)  # fmt: skip
    with pytest.raises(BenchError, match="no finished p2-table cell"):
        run_bench("p2-table", tmp_path / "none", 1, TINY, methods=TWO, report_only=True,
                  progress=False, log=lambda s: None)  # fmt: skip
    # the command line: the same, one line for an empty folder
    args = ["bench", "--suite", "p2-table", "--budget", "quick", "--seeds", "1", "--report-only"]
    assert main([*args, "--out", str(tmp_path / "none")]) != 0
    assert "no finished p2-table cell" in capsys.readouterr().err


@pytest.mark.slow
def test_exploit_suite_attacks_the_tables_own_teams(reference):
    # p2-exploit reuses the p2-table's trained cell (no retraining), attacks it and the
    # scripted reference with two fresh best responses each, and tabulates the curve
    table_eval = cell_dir(reference, plan("p2-table", 1, TINY, methods=["MAPPO"])[0])
    stamp = (table_eval / "eval.json").stat().st_mtime_ns
    res = run_bench(
        "p2-exploit",
        reference,
        1,
        TINY_ATTACK,
        methods=["MAPPO", "voronoi"],
        progress=False,
        log=lambda s: None,
    )
    assert res["ran"] == ["mappo-s0", "voronoi-s0"]
    assert (table_eval / "eval.json").stat().st_mtime_ns == stamp
    out = reference / "p2-exploit"
    rows = list(csv.DictReader((out / "results.csv").read_text().splitlines()))
    assert [(r["method"], r["attack_seed"]) for r in rows] == [
        ("MAPPO", "101"), ("MAPPO", "102"), ("voronoi", "101"), ("voronoi", "102")
    ]  # fmt: skip
    assert all(r["budget_steps"] == "1500" and r["episodes"] == "8" for r in rows)
    for r in rows:
        assert 0.0 <= float(r["success_lo"]) <= float(r["success"]) <= float(r["success_hi"])
        assert r["capture_at_1500"] == r["success"]  # the final point closes the curve
    report = (out / "report.md").read_text()
    assert "| MAPPO | 1 |" in report and "| voronoi | 1 |" in report
    assert (out / "exploit_curves.png").stat().st_size > 0
    assert (out / "exploit_curves_all.png").stat().st_size > 0
    for seed in (101, 102):
        attack = cell_dir(reference, plan("p2-exploit", 1, TINY_ATTACK, ["MAPPO"])[0])
        assert (attack / f"attack-s{seed}" / "exploit.json").is_file()
    # finished: skipped on a rerun
    again = run_bench(
        "p2-exploit", reference, 1, TINY_ATTACK, methods=["MAPPO", "voronoi"], progress=False,
        log=lambda s: None,
    )  # fmt: skip
    assert again["ran"] == [] and again["skipped"] == ["mappo-s0", "voronoi-s0"]


@pytest.mark.slow
def test_scaling_suite_reads_the_tables_team_at_three_pursuers(reference):
    table_cell = plan("p2-table", 1, TINY, methods=["MARL-MHSA"])[0]
    stamp = (cell_dir(reference, table_cell) / "eval.json").stat().st_mtime_ns
    res = run_bench("scaling", reference, 1, TINY, methods=["MARL-MHSA"], progress=False,
                    log=lambda s: None)  # fmt: skip
    assert res["ran"] == ["mhsa-n3-s0", "mhsa-n5-s0", "mhsa-n8-s0"]
    assert (cell_dir(reference, table_cell) / "eval.json").stat().st_mtime_ns == stamp
    assert sorted(p.name for p in (reference / "cells" / "scaling" / "mhsa-n3-s0").iterdir()) == [
        "cell.json"
    ]  # no second training: the run folder is the table's
    assert (reference / "cells" / "scaling" / "mhsa-n5-s0" / "eval.json").is_file()
    rows = list(csv.DictReader((reference / "scaling" / "results.csv").read_text().splitlines()))
    table = list(csv.DictReader(_csv(reference).decode().splitlines()))
    three = [r for r in rows if r["n_pursuers"] == "3"]
    assert [(r["evader"], r["success"]) for r in three] == [
        (r["evader"], r["success"]) for r in table if r["method"] == "MARL-MHSA"
    ]
    assert {r["n_pursuers"] for r in rows} == {"3", "5", "8"}
    assert (reference / "scaling" / "scaling.png").stat().st_size > 0


def test_worst_attack_curves_interpolate_take_the_worst_and_average():
    def attack(points):  # (million steps, capture) -> an attack's curve
        return {"curve": [{"env_steps": m * 1e6, "success_rate": c} for m, c in points]}

    def rec(seed, *attacks):
        return {"cell": {"method": "T", "n_pursuers": 3, "seed": seed}, "attacks": list(attacks)}

    records = [
        rec(0, attack([(0.0, 1.0), (0.2, 0.6)]), attack([(0.0, 1.0), (0.1, 0.5), (0.3, 0.5)])),
        rec(1, attack([(0.0, 1.0), (0.2, 1.0)]), attack([(0.0, 0.8), (0.2, 0.8)])),
    ]
    (rows,) = bench_report.worst_attack_curves(records, step_m=0.1).values()
    assert [r["env_steps_m"] for r in rows] == pytest.approx([0.0, 0.1, 0.2])  # the shortest
    # seed 0's worst: min(1.0, 1.0), min(0.8, 0.5), min(0.6, 0.5); seed 1's: 0.8 throughout
    assert [r["success_rate"] for r in rows] == pytest.approx([0.9, 0.65, 0.65])
    _, lo, hi = t_interval([0.5, 0.8])
    assert (rows[1]["success_rate_lo"], rows[1]["success_rate_hi"]) == (0.0, 1.0)  # clipped
    assert lo < 0.0 and hi > 1.0
    # curves start where their first evaluation was, not at 0; a seed with an attack that
    # has no curve is left out, not tabulated from its other attack
    late = [
        rec(0, attack([(0.05, 1.0), (0.3, 0.6)]), attack([(0.12, 0.9), (0.3, 0.3)])),
        rec(1, attack([(0.0, 0.2), (0.3, 0.2)]), {"curve": []}),
    ]
    (rows,) = bench_report.worst_attack_curves(late, step_m=0.1).values()
    assert [r["env_steps_m"] for r in rows] == pytest.approx([0.12, 0.2, 0.3])
    assert rows[-1]["success_rate"] == pytest.approx(0.3) and "success_rate_lo" not in rows[-1]


def test_exploit_plan_defaults_to_the_best_methods_and_voronoi():
    cells = plan("p2-exploit", 2, QUICK)
    assert [(c.method, c.seed) for c in cells] == [
        (m, s)
        for m in ("MARL-MHSA", "MARL-MHSA (co-trained)", "MAPPO", "QMIX", "voronoi")
        for s in (0, 1)
    ]
    table = {c.key: c for c in plan("p2-table", 2, QUICK)}
    for c in cells:  # the same team as the table's cell, then attacked
        assert (c.config, c.overrides, c.team) == (
            table[c.key].config, table[c.key].overrides, table[c.key].team
        )  # fmt: skip
        assert c.attack_steps == QUICK.attack_steps
    # a learned team's seeds are different teams, each attacked by 101 and 102; a scripted
    # team is the same team at every seed, so its seeds get other attackers (a copy of seed
    # 0's attacks would be the same evader, bitwise)
    seeds = {(c.method, c.seed): c.attack_seeds for c in cells}
    assert seeds[("MAPPO", 0)] == seeds[("MAPPO", 1)] == (101, 102)
    assert (seeds[("voronoi", 0)], seeds[("voronoi", 1)]) == ((101, 102), (1101, 1102))
    assert plan("p2-exploit", 1, FULL)[0].attack_steps == 1_600_000


def test_ray_backend_gives_the_local_results(reference, tmp_path):
    ray = pytest.importorskip("ray")
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    try:
        out = tmp_path / "ray"
        res = run_bench(
            "p2-table", out, 1, TINY, backend="ray", methods=TWO, progress=False, log=print
        )
    finally:
        ray.shutdown()
    assert res["ran"] == ["mhsa-s0", "mappo-s0"]
    assert _csv(out) == _csv(reference)


# -- the command line --------------------------------------------------------------------------


def test_cli_without_ray_names_the_extra(tmp_path, monkeypatch, capsys):
    monkeypatch.setitem(sys.modules, "ray", None)  # `import ray` raises ImportError
    code = main(["bench", "--suite", "p2-table", "--backend", "ray", "--out", str(tmp_path / "b")])
    err = capsys.readouterr().err
    assert code == 2 and err.count("\n") == 1
    assert err.startswith("shoal: error:") and "pip install 'shoal[ray]'" in err
    assert not (tmp_path / "b").exists()


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--methods", "QMIX"], "not in suite scaling"),
        (["--seeds", "0"], "--seeds must be >= 1"),
        (["--address", "auto"], "--address"),
    ],
)
def test_cli_bad_input_is_one_line(tmp_path, capsys, args, message):
    code = main(["bench", "--suite", "scaling", "--budget", "quick", *args, "--out", str(tmp_path)])
    err = capsys.readouterr().err
    assert code == 2 and err.count("\n") == 1 and message in err
    assert not (tmp_path / "cells").exists()


def test_an_interrupted_cell_stops_the_driver_before_another_cell_starts(monkeypatch):
    """A cell interrupted in its worker (SIGTERM to that worker, or Ctrl-C) stops the driver;
    no queued cell starts after it (a pool fed every cell at once started the next one, and
    waited for it, hours at the full budget)."""
    started: list[str] = []
    in_flight: list[int] = []  # cells handed to the pool and not finished, at each hand-over

    class Pool(ThreadPoolExecutor):  # the local backend's pool, in threads
        def __init__(
            self, max_workers, mp_context=None, max_tasks_per_child=None, initializer=None
        ):
            super().__init__(max_workers=max_workers)
            self.handed = []

        def submit(self, fn, *args):
            self.handed = [f for f in self.handed if not f.done()]
            fut = super().submit(fn, *args)
            self.handed.append(fut)
            in_flight.append(len(self.handed))
            return fut

    def fake_cell(cell, root):
        started.append(cell.key)
        if cell.key == "mhsa-s0":
            raise Interrupted(f"{root}/{cell.key}")
        return {"key": cell.key}

    monkeypatch.setattr(bench, "ProcessPoolExecutor", Pool)
    monkeypatch.setattr(bench, "run_cell", fake_cell)
    cells = plan("p2-table", 2, TINY, methods=TWO)
    seen = []

    def done(cell, record, exc):
        seen.append(cell.key)
        if isinstance(exc, Interrupted):
            raise Interrupted(cell.key)

    with pytest.raises(Interrupted, match="saved their checkpoints"):
        bench._run_local(cells, "/tmp/unused", 1, done)
    assert started == ["mhsa-s0"] and seen == ["mhsa-s0"]
    # a process pool moves a submitted cell to a worker's queue at once, out of reach of an
    # interrupt: so cells are handed over only while a worker is free
    assert max(in_flight) == 1
    # without an interrupt every cell runs, at most `jobs` at a time
    started.clear()
    monkeypatch.setattr(bench, "run_cell", lambda cell, root: started.append(cell.key) or {})
    in_flight.clear()
    bench._run_local(cells, "/tmp/unused", 2, lambda *a: None)
    assert sorted(started) == sorted(c.key for c in cells) and max(in_flight) <= 2


def test_cells_run_part_trained_first_then_seed_by_seed(monkeypatch, tmp_path):
    # a suite stopped part-way leaves whole rows at fewer seeds (what --report-only tables)
    cells = plan("p2-table", 2, TINY, methods=TWO)
    assert [c.key for c in cells] == ["mhsa-s0", "mhsa-s1", "mappo-s0", "mappo-s1"]
    assert [c.key for c in bench.run_order(cells, tmp_path)] == [
        "mhsa-s0", "mappo-s0", "mhsa-s1", "mappo-s1"
    ]  # fmt: skip
    # a cell a killed run left a checkpoint of goes first, wherever it is in the plan
    ckpt = cell_dir(tmp_path, cells[3]) / "checkpoints" / "last.pt"
    ckpt.parent.mkdir(parents=True)
    ckpt.write_bytes(b"")
    order = ["mappo-s1", "mhsa-s0", "mappo-s0", "mhsa-s1"]
    assert [c.key for c in bench.run_order(cells, tmp_path)] == order
    # and run_bench hands the cells over in that order
    handed: list[str] = []

    def hand_over(todo, *args):
        handed.extend(c.key for c in todo)
        raise Interrupted("stopped")  # nothing trained: stop before the outputs

    monkeypatch.setattr(bench, "_run_local", hand_over)
    with pytest.raises(Interrupted):
        run_bench("p2-table", tmp_path, 2, TINY, methods=TWO, progress=False, log=lambda s: None)
    assert handed == order
    # an exploit cell whose team (the table's cell) a killed run left part-trained goes first
    attacks = plan("p2-exploit", 2, TINY, methods=["MARL-MHSA", "voronoi"])
    ckpt = bench.team_dir(tmp_path, attacks[1]) / "checkpoints" / "last.pt"
    assert ckpt.parent.parent == cell_dir(tmp_path, cells[1])  # the table's mhsa-s1
    ckpt.parent.mkdir(parents=True)
    ckpt.write_bytes(b"")
    assert [(c.method, c.seed) for c in bench.run_order(attacks, tmp_path)] == [
        ("MARL-MHSA", 1), ("MARL-MHSA", 0), ("voronoi", 0), ("voronoi", 1)
    ]  # fmt: skip
    # a finished run keeps its last.pt beside its eval.json: that team (and a finished
    # attack under the cell's folder) is not part-trained, the order is seed by seed again
    (ckpt.parent.parent / "eval.json").write_text("{}")
    attack = cell_dir(tmp_path, attacks[0]) / "attack-s101" / "evader"
    (attack / "checkpoints").mkdir(parents=True)
    (attack / "checkpoints" / "last.pt").write_bytes(b"")
    (attack / "eval.json").write_text("{}")
    assert [(c.method, c.seed) for c in bench.run_order(attacks, tmp_path)] == [
        ("MARL-MHSA", 0), ("voronoi", 0), ("MARL-MHSA", 1), ("voronoi", 1)
    ]  # fmt: skip


def test_a_broken_pool_marks_the_remaining_cells_failed(monkeypatch):
    """A worker that dies outright breaks the process pool: every cell not yet run is
    reported failed (the driver's 'N cell(s) failed' error), not a traceback."""

    class Broken(ThreadPoolExecutor):
        def __init__(
            self, max_workers, mp_context=None, max_tasks_per_child=None, initializer=None
        ):
            super().__init__(max_workers=max_workers)
            self.calls = 0

        def submit(self, fn, *args):
            self.calls += 1
            if self.calls > 1:
                raise bench.BrokenProcessPool("a worker died")
            return super().submit(fn, *args)

    monkeypatch.setattr(bench, "ProcessPoolExecutor", Broken)
    monkeypatch.setattr(bench, "run_cell", lambda cell, root: {})
    cells = plan("p2-table", 2, TINY, methods=TWO)
    seen = []
    bench._run_local(cells, "/tmp/unused", 1, lambda c, r, e: seen.append((c.key, type(e))))
    assert [k for k, _ in seen] == [c.key for c in cells]
    assert seen[0][1] is type(None) and {t for _, t in seen[1:]} == {bench.BrokenProcessPool}


def test_sigterm_to_the_driver_stops_it_like_ctrl_c(monkeypatch):
    """SIGTERM to the driver (``kill PID``, a batch system's stop) interrupts the run: the
    running cells are told to save and stop, no further cell starts, and the driver raises
    Interrupted. Its default action killed the driver alone and left the workers orphaned."""
    started: list[str] = []
    ours: list[int] = []  # the handler before the run: reached only if the driver's is missing
    previous = signal.signal(signal.SIGTERM, lambda signum, frame: ours.append(signum))

    class Pool(ThreadPoolExecutor):
        def __init__(
            self, max_workers, mp_context=None, max_tasks_per_child=None, initializer=None
        ):
            super().__init__(max_workers=max_workers)

    def fake_cell(cell, root):
        started.append(cell.key)
        os.kill(os.getpid(), signal.SIGTERM)  # delivered to the driver's main thread
        time.sleep(0.2)
        return {"key": cell.key}

    monkeypatch.setattr(bench, "ProcessPoolExecutor", Pool)
    monkeypatch.setattr(bench, "run_cell", fake_cell)
    cells = plan("p2-table", 2, TINY, methods=TWO)
    try:
        with pytest.raises(Interrupted, match="saved their checkpoints"):
            bench._run_local(cells, "/tmp/unused", 1, lambda *a: None)
        assert started == [cells[0].key] and ours == []
        # the driver's handler is gone after the run: ours is back
        os.kill(os.getpid(), signal.SIGTERM)
        time.sleep(0.05)
        assert ours == [signal.SIGTERM]
    finally:
        signal.signal(signal.SIGTERM, previous)


def test_a_held_ctrl_c_stops_the_bench_with_checkpoints_and_no_traceback(tmp_path):
    # a terminal's Ctrl-C reaches the driver and both workers (one process group), then again
    # every 2 ms until the driver exits: the workers stop at a loop boundary and save, the
    # driver waits for them; one landing in a worker after its cell, or in the driver's
    # wait, used to print a traceback
    out = tmp_path / "held"
    cmd = [sys.executable, "-m", "shoal.cli", "bench", "--suite", "p2-table", "--budget",
           "quick", "--seeds", "1", "--methods", "MARL-MHSA,MAPPO", "--jobs", "2", "--out",
           str(out)]  # fmt: skip
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    with (tmp_path / "held.stderr").open("w") as err:
        proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=err, text=True, env=env,
                                start_new_session=True)  # fmt: skip
    runs = [cell_dir(out, c) for c in plan("p2-table", 1, QUICK, methods=["MARL-MHSA", "MAPPO"])]
    deadline = time.monotonic() + 300
    while not all((r / "metrics.csv").is_file() for r in runs):  # both training loops began
        assert proc.poll() is None, proc.communicate()[0]
        assert time.monotonic() < deadline, "the cells did not start"
        time.sleep(0.1)
    deadline = time.monotonic() + 120
    while proc.poll() is None and time.monotonic() < deadline:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(proc.pid, signal.SIGINT)
        time.sleep(0.002)
    if proc.poll() is None:
        os.killpg(proc.pid, signal.SIGKILL)
    stdout = proc.communicate(timeout=30)[0]
    stderr = (tmp_path / "held.stderr").read_text()
    assert proc.returncode == 130, stderr  # saved, resumable, and not a success
    assert "Traceback" not in stdout + stderr
    assert "interrupted in" in stdout and "it resumes" in stdout
    for run in runs:  # each saved where it stopped, and the suite resumes from there
        assert (run / "checkpoints" / "last.pt").is_file(), run
        assert not (run / "cell.json").exists()
