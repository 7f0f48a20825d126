"""The Lightning layer: every config runs and its exported params rebuild the trained
filter (with and without the safetensors file), learning recovers the true parameters on
a reduced scenario, the linear_cv fit reaches an independent maximum-likelihood estimate,
npz data gives the same result as simulated data, the state losses are the documented
ones, export from a checkpoint reproduces the learned filter."""

from __future__ import annotations

import math

import pytest
import torch
import yaml
from helpers import CONFIG_DIR, config_paths, first_trial_diverges, quiet_fit, run_npz

from torchekf.io import export_params, load_params, save_data
from torchekf.report import parameter_values
from torchekf.sim import simulate_from_spec
from torchekf.spec import ConfigError, build_filter

CONFIGS = config_paths()
LINEAR_CV = CONFIG_DIR / "linear_cv.yaml"


# The scenarios the README documents; an empty or shrunk CONFIGS would silently skip
# the parametrised tests below (and those of test_float32_long_runs.py).
DOCUMENTED_CONFIGS = {
    "ackermann_lidar",
    "diffdrive_camera",
    "diffdrive_encoders_range_bearing",
    "linear_cv",
    "quadrotor_imu_gps",
    "se3_odometry_stereo",
}


def test_config_discovery_finds_every_documented_config():
    found = {p.stem for p in CONFIGS}
    assert found >= DOCUMENTED_CONFIGS, f"configs found in {CONFIG_DIR}: {sorted(found)}"


@pytest.mark.parametrize("config", CONFIGS, ids=lambda p: p.stem)
def test_every_config_runs_with_fast_dev_run(config, tmp_path):
    # Eager: compiling the step for one evaluation cost 70 s of diffdrive_camera's 72 s;
    # the reduced camera run below trains through the config's compile_training.
    cli = quiet_fit(
        config,
        tmp_path,
        "--trainer.fast_dev_run",
        "true",
        "--model.compile_training",
        "false",
        "--data.simulation.num_sequences",
        "4",
        "--data.simulation.num_steps",
        "5",
        "--data.num_val_sequences",
        "2",
    )
    assert torch.isfinite(cli.trainer.callback_metrics["train_loss"])
    ekf, dt = load_params(tmp_path / "learned.yaml")
    assert dt == yaml.safe_load(config.read_text())["data"]["simulation"]["dt"]
    learned = cli.model.summary["learned"]
    # Every learned value has its truth (the true filter also reports its fixed values).
    assert learned and set(learned) <= set(cli.model.summary["true"])
    trained = cli.model.ekf
    assert learned != pytest.approx(cli.model.summary["initial"], rel=1e-9)  # the step moved
    # The exported pair rebuilds the trained filter bit for bit ...
    torch.testing.assert_close(ekf.state_dict(), trained.state_dict(), rtol=0, atol=0)
    # ... and the YAML alone to float64 round-off: the same values and the same filter
    # outputs on the held-out sequences (its parameterisation may differ, e.g. intrinsics).
    (tmp_path / "learned.safetensors").unlink()
    from_yaml, _ = load_params(tmp_path / "learned.yaml")
    values = parameter_values(from_yaml)
    assert {k: values[k] for k in learned} == pytest.approx(learned, rel=1e-12, abs=1e-15)
    data = cli.datamodule.val_data
    with torch.no_grad():
        a, b = run_npz(trained, data), run_npz(from_yaml, data)
    assert a.count.sum() > 0
    for name in ("mean", "cov", "log_likelihood", "nis"):
        torch.testing.assert_close(getattr(b, name), getattr(a, name), rtol=1e-10, atol=1e-10)


def test_unknown_config_key_is_an_error(tmp_path):
    cfg = yaml.safe_load(LINEAR_CV.read_text())
    cfg["model"]["filter"]["process_noise"]["sigma"] = 1.0
    path = tmp_path / "bad.yaml"
    path.write_text(yaml.safe_dump(cfg))
    with pytest.raises(ValueError, match=r"unknown key\(s\) \['sigma'\] in filter.process_noise"):
        quiet_fit(path, tmp_path, "--trainer.fast_dev_run", "true")
    with pytest.raises(SystemExit):
        quiet_fit(LINEAR_CV, tmp_path, "--model.learning_rate", "3")


def test_camera_learning_recovers_intrinsics_and_noise_on_a_reduced_run(tmp_path):
    """A smaller default run (64 sequences × 100 steps): the same wrong start converges."""
    cli = quiet_fit(
        CONFIG_DIR / "diffdrive_camera.yaml",
        tmp_path,
        "--data.simulation.num_sequences",
        "64",
        "--data.simulation.num_steps",
        "100",
        "--data.num_val_sequences",
        "16",
        "--trainer.max_epochs",
        "6",
    )
    s = cli.model.summary
    learned, true, initial = s["learned"], s["true"], s["initial"]
    # The start is the config's stated wrong one: σ ×3 or ÷3, f ±10 %, c ±20 px.
    assert initial["camera.fx"] == pytest.approx(1.1 * true["camera.fx"])
    assert initial["camera.fy"] == pytest.approx(0.9 * true["camera.fy"])
    assert initial["camera.cx"] == pytest.approx(true["camera.cx"] + 20.0)
    assert initial["camera.cy"] == pytest.approx(true["camera.cy"] - 20.0)
    stds = [k for k in true if ".std[" in k]
    assert len(stds) == 6
    for key in stds:
        assert initial[key] in (pytest.approx(3 * true[key]), pytest.approx(true[key] / 3)), key
    for key in ("camera.fx", "camera.fy"):
        assert abs(learned[key] / true[key] - 1) < 0.005, key
    for key in ("camera.cx", "camera.cy"):
        assert abs(learned[key] - true[key]) < 1.0, key
    for key in stds:
        assert abs(learned[key] / true[key] - 1) < 0.10, key  # fewer data: looser than 5 %
    rmse, ref = s["held_out"]["position_rmse"], s["held_out_true_params"]["position_rmse"]
    assert rmse < 1.02 * ref
    # The config's compile_training: the training evaluations ran the compiled step, and
    # the filter (validation, report, export) is left eager.
    assert cli.model.compile_training and cli.model.ekf._compiled is not None
    assert not cli.model.ekf._compile_failed and not cli.model.ekf.compile_step


def test_compile_training_is_for_the_known_map_filter(tmp_path):
    with pytest.raises(ConfigError, match="compile_training is for the known-map filter"):
        quiet_fit(
            CONFIG_DIR / "diffdrive_camera_slam.yaml",
            tmp_path,
            "--model.compile_training",
            "true",
            "--trainer.fast_dev_run",
            "true",
        )


def constant_velocity_nll(log_q, log_r, data):
    """Mean innovation NLL per step of the 2-D constant-velocity KF with position fixes,
    written from the equations (F = [[I, τI], [0, I]], H = [I, 0], Q = diag(σ_q²),
    R = diag(σ_r²), Joseph update), batched over sequences, differentiable in log σ.

    Args: log_q ``(4,)``, log_r ``(2,)``; data in the npz format (sensor ``position``).
    """
    dt = float(data["dt"])
    z = data["meas_position"][:, :, 0]
    measured = data["mask_position"][:, :, 0] & torch.isfinite(z).all(-1)
    eye = torch.eye(2)
    F = torch.cat((torch.cat((eye, dt * eye), 1), torch.cat((0 * eye, eye), 1)), 0)
    H = torch.cat((eye, 0 * eye), 1)
    Q, R = torch.diag(torch.exp(2 * log_q)), torch.diag(torch.exp(2 * log_r))
    x, P = data["initial_mean"], data["initial_cov"]
    total = 0.0
    for t in range(z.shape[1]):
        x, P = x @ F.T, F @ P @ F.T + Q
        ok = measured[:, t]
        y = torch.where(ok[:, None], z[:, t] - x @ H.T, 0.0)
        S = H @ P @ H.T + R
        K = torch.linalg.solve(S, H @ P).mT
        A = torch.eye(4) - K @ H
        x = x + ok[:, None] * (K @ y[..., None])[..., 0]
        P = torch.where(ok[:, None, None], A @ P @ A.mT + K @ R @ K.mT, P)
        nis = (y[:, None, :] @ torch.linalg.solve(S, y[..., None]))[:, 0, 0]
        nll = 0.5 * (nis + torch.logdet(S) + 2 * math.log(2 * math.pi))
        total = total + (ok * nll).sum()
    return total / (z.shape[0] * z.shape[1])


def constant_velocity_mle(data, start_std: list[float]) -> list[float]:
    """The maximum-likelihood (σ_q, σ_r) of :func:`constant_velocity_nll`: L-BFGS run to a
    gradient of 1e-12 from ``start_std`` (6 values)."""
    log_std = torch.log(torch.tensor(start_std)).requires_grad_()
    opt = torch.optim.LBFGS(
        [log_std],
        max_iter=200,
        line_search_fn="strong_wolfe",
        tolerance_grad=1e-12,
        tolerance_change=1e-15,
    )

    def closure():
        opt.zero_grad()
        loss = constant_velocity_nll(log_std[:4], log_std[4:], data)
        loss.backward()
        return loss

    for _ in range(3):
        opt.step(closure)
    return torch.exp(log_std).detach().tolist()


def test_npz_data_gives_the_same_learning_as_simulated_data(tmp_path):
    cfg = yaml.safe_load(LINEAR_CV.read_text())
    sim = cfg["data"]["simulation"]
    sim.update(num_sequences=24, num_steps=50)
    train, true_filter = simulate_from_spec(sim)
    val, _ = simulate_from_spec(sim, seed=sim["seed"] + 1, num_sequences=8)
    save_data(tmp_path / "train.npz", train)
    save_data(tmp_path / "val.npz", val)
    cfg["data"].update(num_val_sequences=8)
    cfg["trainer"]["max_epochs"] = 2
    a_path = tmp_path / "a.yaml"
    a_path.write_text(yaml.safe_dump(cfg))
    del cfg["data"]["simulation"], cfg["data"]["num_val_sequences"]
    export_params(true_filter, tmp_path / "true.yaml", dt=0.1)
    cfg["data"].update(
        path=str(tmp_path / "train.npz"),
        val_path=str(tmp_path / "val.npz"),
        reference_params=str(tmp_path / "true.yaml"),
    )
    b_path = tmp_path / "b.yaml"
    b_path.write_text(yaml.safe_dump(cfg))
    a = quiet_fit(a_path, tmp_path / "a").model.summary
    b = quiet_fit(b_path, tmp_path / "b").model.summary
    for key in a["learned"]:
        assert a["learned"][key] == pytest.approx(b["learned"][key], rel=1e-9), key
    # It learned the maximum-likelihood σ of these data, computed independently (from the
    # truth): the design notes measured agreement to 3e-7; L-BFGS stops within 1e-5.
    true_std = [a["true"][k] for k in a["learned"]]
    mle = dict(zip(a["learned"], constant_velocity_mle(train, true_std)))
    assert a["learned"] == pytest.approx(mle, rel=1e-5)
    # The reference filter (here: the truth) is reported and evaluated like the simulator's.
    assert b["true"] == pytest.approx(a["true"], rel=1e-12)
    assert b["held_out_true_params"] == pytest.approx(a["held_out_true_params"], rel=1e-9)


@pytest.mark.parametrize("loss", ["state_nll", "state_mse"])
def test_state_losses_are_the_documented_ones_and_drive_adam(loss, tmp_path):
    """One full-batch epoch is one Adam step: the logged loss is the documented loss at the
    start, written here from its definition (e = x − x̂ on this vector state),

        state_mse = (1/BT) Σ ‖e‖²,   state_nll = (1/BT) Σ ½ (eᵀP⁻¹e + log det P + d log 2π),

    and Adam's first step moves every parameter by lr against the sign of its gradient
    (of that loss, by autograd through the filter)."""
    lr = 0.05
    cli = quiet_fit(
        LINEAR_CV,
        tmp_path,
        "--trainer.max_epochs",
        "1",
        "--data.simulation.num_sequences",
        "8",
        "--data.simulation.num_steps",
        "20",
        "--data.num_val_sequences",
        "2",
        "--model.loss",
        loss,
        "--model.optimizer",
        f"{{name: adam, lr: {lr}}}",
    )
    data = cli.datamodule.train_data
    start = build_filter(yaml.safe_load(LINEAR_CV.read_text())["model"]["filter"])
    res = run_npz(start, data)
    err = data["states"] - res.mean
    if loss == "state_mse":
        value = err.pow(2).sum(-1).mean()
    else:
        quad = (err[..., None, :] @ torch.linalg.solve(res.cov, err[..., None]))[..., 0, 0]
        value = 0.5 * (quad + torch.logdet(res.cov) + 4 * math.log(2 * math.pi)).mean()
    logged = cli.trainer.callback_metrics["train_loss"]
    torch.testing.assert_close(logged, value.detach(), rtol=1e-12, atol=0)
    value.backward()
    moved = dict(cli.model.ekf.named_parameters())
    for name, p in start.named_parameters():
        # Bias-corrected first moments m̂ = g, v̂ = g²: the step is lr·g/(|g| + ε), ε = 1e-8.
        assert (p.grad.abs() > 1e-4).all(), name
        expected = p.detach() - lr * p.grad / (p.grad.abs() + 1e-8)
        torch.testing.assert_close(
            moved[name].detach(), expected, rtol=0, atol=1e-12, msg=lambda m, n=name: f"{n}: {m}"
        )


def test_export_command_from_checkpoint_reproduces_learned_filter(tmp_path):
    from torchekf.cli import main

    cli = quiet_fit(
        LINEAR_CV,
        tmp_path,
        "--trainer.max_epochs",
        "1",
        "--data.simulation.num_sequences",
        "8",
        "--data.simulation.num_steps",
        "20",
        "--data.num_val_sequences",
        "2",
    )
    ckpt = next(tmp_path.rglob("*.ckpt"))
    main(["export", "--checkpoint", str(ckpt), "--output", str(tmp_path / "exp.yaml")])
    ekf, dt = load_params(tmp_path / "exp.yaml")
    assert dt == 0.1
    for key, value in cli.model.ekf.state_dict().items():
        assert torch.equal(ekf.state_dict()[key], value), key


def test_num_threads_option(tmp_path):
    previous = torch.get_num_threads()
    try:
        quiet_fit(
            LINEAR_CV,
            tmp_path,
            "--trainer.fast_dev_run",
            "true",
            "--data.simulation.num_sequences",
            "2",
            "--data.simulation.num_steps",
            "3",
            "--data.num_val_sequences",
            "1",
            "--model.num_threads",
            "1",
        )
        assert torch.get_num_threads() == 1
    finally:
        torch.set_num_threads(previous)
    with pytest.raises(ValueError, match="num_threads must be >= 1"):
        quiet_fit(
            LINEAR_CV,
            tmp_path,
            "--trainer.fast_dev_run",
            "true",
            "--model.num_threads",
            "0",
        )


# linear_cv on 16 sequences of 40 steps (4 held out), up to 40 epochs: L-BFGS converges
# in a few.
SMALL_FIT = (
    "--data.simulation.num_sequences",
    "16",
    "--data.simulation.num_steps",
    "40",
    "--data.num_val_sequences",
    "4",
    "--trainer.max_epochs",
    "40",
)


def test_fit_stops_after_an_epoch_that_moves_no_parameter(tmp_path):
    """Full-batch L-BFGS converges in a few epochs on linear_cv; the fit then stops
    instead of running to max_epochs, and it stops exactly after a no-progress epoch."""
    cli = quiet_fit(LINEAR_CV, tmp_path, *SMALL_FIT)
    history = cli.model.history  # row 0: initial values, row e + 1: after epoch e
    assert 3 <= len(history) < 41
    last, before = history[-1], history[-2]
    assert last == pytest.approx(before, rel=1e-5, abs=1e-9)  # the epoch that moved nothing
    assert history[-3] != before  # ... was the first one: the one before it moved


@pytest.mark.parametrize("search", ["approximate_wolfe", "strong_wolfe"])
def test_a_diverged_line_search_trial_does_not_end_the_fit(search, tmp_path, monkeypatch, capsys):
    """The fit's first line-search trial raises FilterDivergenceError (as a float32
    update that lost definiteness does): with either line search (strong Wolfe is
    float64's default, approximate Wolfe float32's) the trial is a wall, the search
    shrinks the step, and the fit reaches the values of a fit without the failure (the
    same maximum-likelihood estimate); epoch 0 reports the trial."""
    args = (
        *SMALL_FIT,
        "--model.optimizer",
        f"{{name: lbfgs, lr: 1.0, max_iter: 20, history_size: 20, line_search: {search}}}",
    )
    undisturbed = quiet_fit(LINEAR_CV, tmp_path / "a", *args).model
    assert "made the filter diverge" not in capsys.readouterr().out
    calls = first_trial_diverges(monkeypatch)
    disturbed = quiet_fit(LINEAR_CV, tmp_path / "b", *args).model
    out = capsys.readouterr().out.splitlines()
    reports = [line for line in out if "made the filter diverge" in line]
    assert reports == [
        "epoch 0: 1 line-search trial(s) made the filter diverge; the search stepped back from them"
    ]
    inner = disturbed.trainer.optimizers[0]
    assert inner.state[inner._params[0]]["diverged_trials"] == 1
    assert len(calls) > 2
    learned, reference = disturbed.history[-1], undisturbed.history[-1]
    assert learned.keys() == reference.keys()
    for name in reference:
        assert learned[name] == pytest.approx(reference[name], rel=1e-4), name


def test_standard_errors_rows_per_pass_must_be_a_positive_integer(tmp_path):
    with pytest.raises(ConfigError, match="standard_errors_rows_per_pass must be an integer"):
        quiet_fit(
            CONFIG_DIR / "diffdrive_camera.yaml",
            tmp_path,
            "--model.standard_errors_rows_per_pass",
            "0",
            "--trainer.fast_dev_run",
            "true",
        )


@pytest.mark.parametrize(
    ("dtype", "line_search", "expected"),
    [
        ("float64", None, "strong_wolfe"),
        ("float32", None, "approximate_wolfe"),
        ("float64", "approximate_wolfe", "approximate_wolfe"),
        ("float32", "strong_wolfe", "strong_wolfe"),
    ],
)
def test_line_search_defaults_by_dtype(dtype, line_search, expected):
    """float64 keeps torch's strong-Wolfe L-BFGS (so its fits are unchanged); float32
    gets the round-off-tolerant search; an explicit choice wins."""
    from training.module import EKFLearner

    spec = yaml.safe_load((CONFIG_DIR / "linear_cv.yaml").read_text())["model"]["filter"]
    optimizer = {"name": "lbfgs", **({"line_search": line_search} if line_search else {})}
    opt = EKFLearner(filter=spec, dtype=dtype, optimizer=optimizer).configure_optimizers()
    assert isinstance(opt, torch.optim.LBFGS)
    assert opt.line_search_fn == expected


def test_the_learners_backward_pass_pauses_the_cyclic_collector():
    """Lightning calls the module's ``backward``: the gradient flows with Python's cyclic
    collector off (the hook sees it) and the collector is on again after it."""
    import gc

    from training.module import EKFLearner

    spec = yaml.safe_load((CONFIG_DIR / "linear_cv.yaml").read_text())["model"]["filter"]
    learner = EKFLearner(filter=spec)
    x = torch.ones(2, requires_grad=True)
    seen = []
    y = x * 3.0
    y.register_hook(lambda grad: seen.append(gc.isenabled()))
    learner.backward(y.sum())
    assert seen == [False] and gc.isenabled()
    torch.testing.assert_close(x.grad, torch.full((2,), 3.0))
