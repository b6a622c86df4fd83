"""``shoal simulate`` and ``shoal calibrate``: outputs, their consistency, and bad input."""

from __future__ import annotations

import json

import pytest
from PIL import Image

from shoal.cli import main, replace_section
from shoal.evaluate import wilson_interval
from shoal.policies import EVADERS, PURSUERS

SUMMARY_KEYS = {
    "episodes",
    "success_rate",
    "success_rate_ci",
    "mean_success_steps",
    "mean_capture_time_s",
    "successes",
    "scenario",
    "pursuers",
    "evader",
    "seed",
    "overrides",
    "n_pursuers",
    "max_steps",
}


def test_simulate_writes_a_consistent_summary_and_pictures(tmp_path, capsys):
    out = tmp_path / "sim"
    argv = ["simulate", "--scenario", "p2", "--episodes", "8", "--out", str(out)]
    rc = main([*argv, "--no-progress", "n_pursuers=2"])
    assert rc == 0
    s = json.loads((out / "summary.json").read_text())
    assert SUMMARY_KEYS <= set(s)
    assert (s["scenario"], s["pursuers"], s["evader"], s["seed"]) == ("p2", "voronoi", "flee", 0)
    assert s["overrides"] == {"n_pursuers": 2} and s["n_pursuers"] == 2
    assert s["episodes"] == 8
    assert s["success_rate"] == s["successes"] / 8
    lo, hi = s["success_rate_ci"]
    assert lo <= s["success_rate"] <= hi
    assert [lo, hi] == pytest.approx(list(wilson_interval(s["successes"], 8)))
    if s["successes"]:
        assert 1 <= s["mean_success_steps"] <= s["max_steps"]
        assert s["mean_capture_time_s"] == pytest.approx(0.5 * s["mean_success_steps"])
    png = Image.open(out / "trajectory.png")
    assert png.format == "PNG" and png.size[0] > 400
    gif = Image.open(out / "episode.gif")
    assert gif.format == "GIF" and gif.n_frames > 5
    line = capsys.readouterr().out.strip()
    assert "\n" not in line
    assert line.startswith("p2: voronoi x2 vs flee: success ")
    assert "over 8 episodes" in line


def test_simulate_is_deterministic_and_no_gif_skips_the_animation(tmp_path):
    runs = []
    for name in ("a", "b"):
        out = tmp_path / name
        argv = ["simulate", "--scenario", "p1", "--pursuers", "pure-pursuit"]
        argv += ["--evader", "sampling", "--episodes", "40", "--seed", "3", "--out", str(out)]
        rc = main([*argv, "--no-gif", "--no-progress", "max_steps=30"])
        assert rc == 0
        assert (out / "trajectory.png").is_file() and not (out / "episode.gif").exists()
        s = json.loads((out / "summary.json").read_text())
        s.pop("wall_s")
        runs.append(s)
    assert runs[0] == runs[1]
    assert runs[0]["max_steps"] == 30 and runs[0]["seed"] == 3 and runs[0]["n_pursuers"] == 2
    if runs[0]["successes"]:
        assert runs[0]["mean_success_steps"] <= 30


@pytest.mark.parametrize(
    "extra,needle",
    [
        (["n_pursuer=2"], "unknown key 'n_pursuer' (did you mean 'n_pursuers'?); allowed keys: "),
        (["n_pursuers"], "expected key=value"),
        (["n_pursuers=two"], "n_pursuers: expected an integer"),
        (["--pursuers", "chase"], "unknown pursuer team 'chase'; choose one of"),
        (["--evader", "hide"], "unknown evader 'hide'; choose one of"),
        (["--scenario", "p9"], "unknown scenario 'p9'"),
        (["--episodes", "0"], "--episodes must be >= 1"),
    ],
)
def test_simulate_bad_input_exits_2_with_one_line(tmp_path, capsys, extra, needle):
    out = tmp_path / "never"
    rc = main(["simulate", "--out", str(out), "--no-progress", *extra])
    assert rc == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("shoal: error: ") and "\n" not in err
    assert needle in err
    if "allowed keys" in needle:
        assert "n_pursuers" in err and "max_steps" in err
    assert not out.exists()  # nothing was started


def test_calibrate_writes_every_team_against_every_evader(tmp_path, capsys):
    doc = tmp_path / "calibration.md"
    doc.write_text(
        "# Calibration\n\nProse that stays.\n\n## p2\n\nthe p2 table stays\n\n"
        "## p1\n\nan old p1 table\n\n## Notes\n\nkept too\n"
    )
    rc = main(["calibrate", "--scenario", "p1", "--episodes", "3", "--out", str(doc)])
    assert rc == 0
    text = doc.read_text()
    assert text.startswith("# Calibration\n\nProse that stays.\n\n## p2\n\nthe p2 table stays\n")
    assert "an old p1 table" not in text
    assert text.endswith("## Notes\n\nkept too\n")
    section = text[text.index("## p1\n") : text.index("## Notes")]
    rows = [ln for ln in section.splitlines() if ln.startswith("| ")]
    assert rows[0] == "| pursuers | " + " | ".join(EVADERS) + " |"
    labels = [r.split(" | ")[0][2:] for r in rows[1:]]
    assert labels == [f"{t} x2" for t in PURSUERS] + ["pure-pursuit x1"]
    for r in rows[1:]:
        cells = r.strip("| ").split(" | ")[1:]
        assert len(cells) == len(EVADERS)
        for c in cells:  # "rate [lo, hi] / steps" over 3 episodes
            rate = float(c.split(" [")[0])
            assert rate in (0.0, 33.3, 66.7, 100.0)
    assert "3 episodes per cell" in section and "Calibration targets" in section
    assert capsys.readouterr().out.rstrip().endswith(f"-> {doc}")


def test_calibrate_bad_override_exits_2(tmp_path, capsys):
    doc = tmp_path / "c.md"
    assert main(["calibrate", "--scenario", "p1", "--out", str(doc), "bogus=1"]) == 2
    assert "unknown key 'bogus'" in capsys.readouterr().err
    assert not doc.exists()


def test_replace_section_keeps_everything_else():
    doc = "# T\n\nintro\n\n## p2\n\nold p2\n\n## p1\n\nold p1\n"
    new = replace_section(doc, "p2", "## p2\n\nnew p2\n")
    assert new == "# T\n\nintro\n\n## p2\n\nnew p2\n\n## p1\n\nold p1\n"
    last = replace_section(doc, "p1", "## p1\n\nnew p1\n")
    assert last == "# T\n\nintro\n\n## p2\n\nold p2\n\n## p1\n\nnew p1\n"
    added = replace_section(doc, "p2 (max_steps=200)", "## p2 (max_steps=200)\n\nx\n")
    assert added == doc + "\n## p2 (max_steps=200)\n\nx\n"
    fresh = replace_section("", "p1", "## p1\n\nt\n")
    assert fresh.startswith("# ") and fresh.endswith("\n\n## p1\n\nt\n")
    # a heading that only starts with the name is another section
    assert replace_section("## p10\n\nz\n", "p1", "## p1\n") == "## p10\n\nz\n\n## p1\n"
