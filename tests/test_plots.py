"""Every picture is produced (PNG files, non-empty) from the library and the CLI."""

from __future__ import annotations

from pathlib import Path

from helpers import camera_data, camera_filter

from torchekf.cli import main
from torchekf.io import export_params, save_data
from torchekf.plots import plot_convergence, plot_filter_run

PNG = b"\x89PNG\r\n\x1a\n"


def assert_png(path: Path) -> None:
    data = path.read_bytes()
    assert data[:8] == PNG and len(data) > 5_000, path


def test_filter_run_pictures_and_convergence(tmp_path):
    ekf = camera_filter()
    data = camera_data(ekf, batch=4, steps=20)
    paths = plot_filter_run(ekf, data, tmp_path, sequence=1)
    assert [p.name for p in paths] == ["trajectory.png", "nis.png", "innovations.png"]
    for p in paths:
        assert_png(p)
    history = [{"Q.std[x]": 0.09, "camera.fx": 570.0}, {"Q.std[x]": 0.031, "camera.fx": 521.0}]
    path = plot_convergence(history, tmp_path / "conv.png", {"Q.std[x]": 0.03, "camera.fx": 520})
    assert_png(path)
    assert_png(plot_convergence(history, tmp_path / "conv_no_truth.png"))
    assert not list(tmp_path.glob(".*partial*"))


def test_plot_command(tmp_path):
    ekf = camera_filter()
    save_data(tmp_path / "d.npz", camera_data(ekf, batch=2, steps=10))
    params, _ = export_params(ekf, tmp_path / "p.yaml", 0.1)
    out = tmp_path / "pics"
    main(
        [
            "plot",
            "--params",
            str(params),
            "--input",
            str(tmp_path / "d.npz"),
            "--output-dir",
            str(out),
        ]
    )
    assert sorted(p.name for p in out.iterdir()) == [
        "innovations.png",
        "nis.png",
        "trajectory.png",
    ]
    for p in out.iterdir():
        assert_png(p)
