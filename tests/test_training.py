"""The Lightning layer: every config runs, learning recovers the true parameters on a
reduced scenario, npz data gives the same result as simulated data, export from a
checkpoint reproduces the learned filter."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch
import yaml
from helpers import quiet_fit

from torchekf.io import export_params, load_params, save_data
from torchekf.sim import simulate_from_spec

CONFIGS = sorted(Path("configs").glob("*.yaml"))


@pytest.mark.parametrize("config", CONFIGS, ids=lambda p: p.stem)
def test_every_config_runs_with_fast_dev_run(config, tmp_path):
    cli = quiet_fit(
        config,
        tmp_path,
        "--trainer.fast_dev_run",
        "true",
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


def test_unknown_config_key_is_an_error(tmp_path):
    cfg = yaml.safe_load(Path("configs/linear_cv.yaml").read_text())
    cfg["model"]["filter"]["process_noise"]["sigma"] = 1.0
    path = tmp_path / "bad.yaml"
    path.write_text(yaml.safe_dump(cfg))
    with pytest.raises(ValueError, match=r"unknown key\(s\) \['sigma'\] in filter.process_noise"):
        quiet_fit(path, tmp_path, "--trainer.fast_dev_run", "true")
    with pytest.raises(SystemExit):
        quiet_fit(Path("configs/linear_cv.yaml"), tmp_path, "--model.learning_rate", "3")


def test_camera_learning_recovers_intrinsics_and_noise_on_a_reduced_run(tmp_path):
    """A smaller default run (64 sequences × 100 steps): the same wrong start converges."""
    cli = quiet_fit(
        Path("configs/diffdrive_camera.yaml"),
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
    learned, true = s["learned"], s["true"]
    for key in ("camera.fx", "camera.fy"):
        assert abs(learned[key] / true[key] - 1) < 0.005, key
    for key in ("camera.cx", "camera.cy"):
        assert abs(learned[key] - true[key]) < 1.0, key
    for key in [k for k in true if ".std[" in k]:
        assert abs(learned[key] / true[key] - 1) < 0.10, key  # fewer data: looser than 5 %
    rmse, ref = s["held_out"]["position_rmse"], s["held_out_true_params"]["position_rmse"]
    assert rmse < 1.02 * ref


def test_npz_data_gives_the_same_learning_as_simulated_data(tmp_path):
    cfg = yaml.safe_load(Path("configs/linear_cv.yaml").read_text())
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
    assert a["learned"]["Q.std[px]"] != pytest.approx(0.15)  # it did learn
    # The reference filter (here: the truth) is reported and evaluated like the simulator's.
    assert b["true"] == pytest.approx(a["true"], rel=1e-12)
    assert b["held_out_true_params"] == pytest.approx(a["held_out_true_params"], rel=1e-9)


def test_state_losses_and_adam_run(tmp_path):
    for loss, opt in (("state_nll", "lbfgs"), ("state_mse", "adam")):
        cli = quiet_fit(
            Path("configs/linear_cv.yaml"),
            tmp_path / loss,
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
            f"{{name: {opt}}}",
        )
        assert torch.isfinite(cli.trainer.callback_metrics["train_loss"])


def test_export_command_from_checkpoint_reproduces_learned_filter(tmp_path):
    from torchekf.cli import main

    cli = quiet_fit(
        Path("configs/linear_cv.yaml"),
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
            Path("configs/linear_cv.yaml"),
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
            Path("configs/linear_cv.yaml"),
            tmp_path,
            "--trainer.fast_dev_run",
            "true",
            "--model.num_threads",
            "0",
        )
