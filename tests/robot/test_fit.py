"""The dynamics fit (docs/robot.md) and `shoal fit-dynamics`."""

import json
import pickle

import pytest
import torch

from shoal.cli import main
from shoal.robot.dynamics import DEFAULT_TABLE, DEFAULT_WEIGHTS, ForwardModel
from shoal.robot.fit import fit_dynamics, load_trials


def test_shipped_weights_meet_the_figures_without_refitting():
    trials = load_trials(str(DEFAULT_TABLE))
    model = ForwardModel.load()
    pred = model(trials.f_hz, trials.b_deg)
    rmse_v = float(((pred[:, 0] - trials.v) ** 2).mean().sqrt())
    rmse_w = float(((pred[:, 1] - trials.omega) ** 2).mean().sqrt())
    assert rmse_v <= 0.010
    assert rmse_w <= 0.030


@pytest.mark.parametrize("assign", [False, True])
def test_weights_loaded_into_the_model_are_the_ones_it_evaluates(assign):
    # F_s evaluates cached references to its layers; a load_state_dict into its net (with
    # assign=True: new parameter objects) must not leave it evaluating the old weights
    model = ForwardModel.load()
    f, b = torch.tensor([0.5, 1.0, 1.5]), torch.tensor([-20.0, 0.0, 30.0])
    before = model(f, b)
    other = {k: v * 0.5 if "weights" in k else v for k, v in model.net.state_dict().items()}
    model.net.load_state_dict(other, assign=assign)
    after = model(f, b)
    assert not torch.allclose(after, before)
    assert torch.equal(after, ForwardModel(model.net)(f, b))
    # it pickles (env copies do), and a copy refreshes its own layers
    copy = pickle.loads(pickle.dumps(model))
    copy.net.load_state_dict(ForwardModel.load().net.state_dict(), assign=assign)
    assert torch.equal(copy(f, b), before) and torch.equal(model(f, b), after)


def test_fit_dynamics_command_reproduces_shipped_weights(tmp_path, capsys):
    out, rep, plot = tmp_path / "w.pt", tmp_path / "r.json", tmp_path / "fit.png"
    assert main(["fit-dynamics", "--out", str(out), "--report", str(rep), "--plot", str(plot)]) == 0
    report = json.loads(rep.read_text())
    assert set(report) >= {"rmse_v", "rmse_omega", "loo_rmse_v", "loo_rmse_omega", "points"}
    assert report["rmse_v"] <= 0.010 and report["rmse_omega"] <= 0.030
    assert len(report["points"]) == 28
    p = report["points"][3]
    assert [p["f_hz"], p["b_deg"], p["v"], p["omega"]] == pytest.approx([0.5, 0.0, 0.155, 0.0])
    assert abs(p["v_pred"] - p["v"]) < 0.03
    # leave-one-out is honest: worse than in-sample
    assert report["loo_rmse_v"] > report["rmse_v"]
    assert plot.stat().st_size > 10_000
    new = torch.load(out, weights_only=True)["state_dict"]
    shipped = torch.load(str(DEFAULT_WEIGHTS), weights_only=True)["state_dict"]
    # 5e-5: CPUs differ in their float paths (an AVX2 machine refits the shipped weights to
    # 2.5e-6); one optimiser step fewer moves them by 2.6e-4, a 0.1 % lr change by 5.9e-4
    for k in shipped:
        torch.testing.assert_close(new[k], shipped[k], atol=5e-5, rtol=0)
    assert "in-sample RMSE" in capsys.readouterr().out


def test_fit_is_deterministic_for_a_seed():
    trials = load_trials(str(DEFAULT_TABLE))
    a = fit_dynamics(trials, iters=200, seed=4, leave_one_out=False)
    b = fit_dynamics(trials, iters=200, seed=4, leave_one_out=False)
    c = fit_dynamics(trials, iters=200, seed=5, leave_one_out=False)
    assert torch.equal(a.pred, b.pred) and not torch.equal(a.pred, c.pred)


GOOD = "f_hz,b_deg,v,omega\n" + "".join(
    f"{0.5 + 0.1 * k},{-30 + 10 * k},0.1,{0.1 * k}\n" for k in range(7)
)


@pytest.mark.parametrize(
    "text, needle",
    [
        ("f_hz,b_deg,v\n0.5,0,0.1\n", "missing column(s) omega"),
        (GOOD.replace("0.1,0.2\n", "fast,0.2\n", 1), "row 4"),
        (GOOD.replace("0.1,0.30000000000000004", "nan,0.3"), "not finite"),
        ("f_hz,b_deg,v,omega\n0.5,0,0.1,0\n0.8,0,0.2,0\n", "at least 6"),
        (GOOD.replace("-30,", "-300,", 1), "row 2: column b_deg"),
        (GOOD.replace("0.5,", "50,", 1), "column f_hz"),
    ],
)
def test_bad_input_is_one_line_exit_2_and_overwrites_nothing(tmp_path, capsys, text, needle):
    data = tmp_path / "trials.csv"
    data.write_text(text)
    out = tmp_path / "w.pt"
    out.write_bytes(b"keep me")
    assert main(["fit-dynamics", "--data", str(data), "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and str(data) in err and needle in err
    assert out.read_bytes() == b"keep me"


def test_user_csv_fit(tmp_path):
    # a user's robot: a smooth synthetic response; the fit tracks it
    rows = ["f_hz,b_deg,v,omega"]
    for f in (0.6, 0.9, 1.1):
        for b in (-20, -10, 0, 10, 20):
            rows.append(f"{f},{b},{0.3 * f - 0.004 * abs(b):.4f},{0.03 * b * f:.4f}")
    data = tmp_path / "mine.csv"
    data.write_text("\n".join(rows) + "\n")
    out = tmp_path / "mine.pt"
    assert main(["fit-dynamics", "--data", str(data), "--out", str(out)]) == 0
    model = ForwardModel.load(out)
    vw = model(torch.tensor([0.9]), torch.tensor([10.0]))
    assert vw[0, 0] == pytest.approx(0.27 - 0.04, abs=0.02)
    assert vw[0, 1] == pytest.approx(0.27, abs=0.05)
