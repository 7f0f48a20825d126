"""Small shared builders for the tests (no assertions here)."""

from __future__ import annotations

from pathlib import Path

import torch
from lightning.pytorch import Callback

from torchekf.extrinsics import EXAMPLE_URDF, extrinsic_from_urdf
from torchekf.filter import ExtendedKalmanFilter
from torchekf.io import run_on_data
from torchekf.lie_spaces import ProductSpace, SO3Space
from torchekf.manifolds import VectorSpace
from torchekf.models import (
    DifferentialDrive,
    MotionModel,
    ObservationModel,
    PinholeDepthCamera,
    PinholeIntrinsics,
)
from torchekf.noise import DiagonalCovariance, FullCovariance
from torchekf.spec import MOTION_MODELS, OBSERVATION_MODELS

# Anchored at this file, not the working directory: run from elsewhere, a relative
# Path("configs") finds nothing and pytest silently skips the parametrised tests.
REPO_ROOT = Path(__file__).resolve().parents[1]
CONFIG_DIR = REPO_ROOT / "configs"


def config_paths() -> list[Path]:
    """Every training config ``configs/*.yaml`` of the repository, sorted."""
    return sorted(CONFIG_DIR.glob("*.yaml"))


def camera_extrinsic() -> torch.Tensor:
    return extrinsic_from_urdf(EXAMPLE_URDF, "base_link", "camera_optical_link")


def ring_landmarks(num: int = 12, radius: float = 6.0, seed: int = 0) -> torch.Tensor:
    gen = torch.Generator().manual_seed(seed)
    angle = torch.linspace(0, 2 * torch.pi, num + 1)[:-1]
    r = radius + torch.rand(num, generator=gen) * 2.0
    z = torch.rand(num, generator=gen) * 1.5
    return torch.stack((r * torch.cos(angle), r * torch.sin(angle), z), -1)


def camera_filter(num_landmarks: int = 12, full_r: bool = False, skew: float = 0.0):
    cam = PinholeDepthCamera(
        ring_landmarks(num_landmarks),
        PinholeIntrinsics(520.0, 510.0, 318.0, 242.0, skew),
        camera_extrinsic(),
        image_size=(640, 480),
        depth_range=(0.2, 12.0),
    )
    if full_r:
        r = FullCovariance(torch.tensor([[4.0, 0.5, 0.01], [0.5, 3.0, 0.02], [0.01, 0.02, 0.01]]))
    else:
        r = DiagonalCovariance([2.0, 1.5, 0.05])
    q = DiagonalCovariance([0.03, 0.02, 0.01])
    return ExtendedKalmanFilter(DifferentialDrive(), q, {"camera": cam}, {"camera": r})


def camera_data(ekf, batch: int = 3, steps: int = 20, seed: int = 0):
    """Simulated data for ``ekf``: robots at the centre turning in place slowly."""
    from torchekf.sim import simulate

    gen = torch.Generator().manual_seed(seed)
    controls = torch.stack(
        (0.5 + 0.2 * torch.rand(batch, steps, generator=gen), 0.6 * torch.ones(batch, steps)), -1
    )
    x0 = torch.zeros(batch, 3)
    x0[:, 2] = torch.rand(batch, generator=gen) * 6.0 - 3.0
    return simulate(ekf, controls, x0, torch.tensor([0.1, 0.1, 0.05]), 0.1, generator=gen)


def central_difference(fn, x, eps=1e-6):
    """∂fn/∂x by central differences over the last axis of x: ``(*out, n)``."""
    cols = []
    for i in range(x.shape[-1]):
        e = torch.zeros_like(x)
        e[..., i] = eps
        cols.append((fn(x + e) - fn(x - e)) / (2 * eps))
    return torch.stack(cols, -1)


def run_camera(ekf, data, **kw):
    """Run ``ekf`` on a camera data dict (npz format)."""
    return ekf(
        data["controls"],
        {"camera": data["meas_camera"]},
        data["initial_mean"],
        data["initial_cov"],
        float(data["dt"]),
        {"camera": data["mask_camera"]},
        **kw,
    )


# A pose state in the p/R layout (quadrotor / IMU states), with R before p and components
# around them, so slices and column placement are exercised.
PR_SPACE = ProductSpace(
    [("v", VectorSpace(3)), ("R", SO3Space()), ("p", VectorSpace(3)), ("b", VectorSpace(2))]
)


def pose_to_pr_layout(x: torch.Tensor, seed: int = 0) -> torch.Tensor:
    """SE(3)-first states ``(*B, 12 + ...)`` → :data:`PR_SPACE` states with the same pose."""
    gen = torch.Generator().manual_seed(seed)
    top = x[..., :12].reshape(*x.shape[:-1], 3, 4)
    batch = x.shape[:-1]
    return PR_SPACE.join(
        {
            "v": torch.randn(*batch, 3, generator=gen),
            "R": top[..., :3].reshape(*batch, 9),
            "p": top[..., 3],
            "b": torch.randn(*batch, 2, generator=gen),
        }
    )


def pr_other_columns() -> list[int]:
    """Tangent columns of :data:`PR_SPACE` that are neither δp nor δφ."""
    pose_cols = set(range(PR_SPACE.tangent_dim)[PR_SPACE.tangent_slice("p")])
    pose_cols |= set(range(PR_SPACE.tangent_dim)[PR_SPACE.tangent_slice("R")])
    return [i for i in range(PR_SPACE.tangent_dim) if i not in pose_cols]


def quiet_fit(config: Path, tmp_path: Path, *extra: str):
    """``python -m training fit --config config`` into ``tmp_path`` without progress bar or
    model summary, exporting to ``tmp_path/learned.yaml``; ``extra`` are more CLI args.
    The end-of-fit standard errors (a Hessian: minutes on the larger scenarios) and
    pictures (tens of seconds: a trajectory with ellipses per held-out sequence) are off
    unless ``extra`` turns them on (``--model.standard_errors true``,
    ``--model.plots true``); tests/test_fisher.py, tests/test_plots.py and
    tests/test_training_outputs.py check those.
    Returns the LightningCLI."""
    from training.cli import cli_main

    args = [
        "fit",
        "--config",
        str(config),
        "--trainer.default_root_dir",
        str(tmp_path),
        "--trainer.enable_progress_bar",
        "false",
        "--trainer.enable_model_summary",
        "false",
        "--model.export_path",
        str(tmp_path / "learned.yaml"),
        "--model.standard_errors",
        "false",
        "--model.plots",
        "false",
        *extra,
    ]
    return cli_main(args)


def model_from_spec(spec: dict) -> MotionModel | ObservationModel:
    """Rebuild one built-in model from its ``spec()`` (a nested ``base`` spec too).

    The one place in the tests that knows how a model spec maps to a constructor.
    """
    kwargs = {k: v for k, v in spec.items() if k != "class"}
    if isinstance(kwargs.get("base"), dict):
        kwargs["base"] = model_from_spec(kwargs["base"])
    cls = MOTION_MODELS.get(spec["class"]) or OBSERVATION_MODELS[spec["class"]]
    return cls(**kwargs)


def model_outputs(model: MotionModel | ObservationModel, *args) -> dict[str, torch.Tensor]:
    """Everything a model rebuilt from its spec must reproduce, as one dict of tensors.

    Args:
        model: a motion model (``args`` = state ``(*B, n)``, control ``(*B, du)``, dt) or an
            observation model (``args`` = state ``(*B, n)``).

    Returns:
        ``forward``, every output of ``jacobian`` (``jacobian.0``, ``jacobian.1``), ``valid``
        for observation models, every ``state_dict`` entry (``state.<name>``) and whether it
        is a learnable parameter (``learnable.<name>``, a bool tensor).
    """
    out = {"forward": model(*args)}
    for i, value in enumerate(model.jacobian(*args)):
        out[f"jacobian.{i}"] = value
    if isinstance(model, ObservationModel):
        out["valid"] = model.valid(*args)
    params = dict(model.named_parameters())
    for name, value in model.state_dict().items():
        out[f"state.{name}"] = value
        out[f"learnable.{name}"] = torch.tensor(name in params)
    return out


def run_npz(ekf, data, **kw):
    """Run ``ekf`` on a data dict of the npz format, every ``meas_<name>`` sensor in it."""
    return run_on_data(ekf, data, **kw)


def first_trial_diverges(monkeypatch) -> list[None]:
    """Patch :meth:`ExtendedKalmanFilter.forward` so that its second call with gradients
    — a fit's first line-search trial (the first call: the starting point) — raises
    FilterDivergenceError, as a float32 update that lost definiteness does. Returns the
    list that gets one entry per call with gradients; ``monkeypatch.undo()`` restores
    the filter."""
    calls: list[None] = []
    monkeypatch.setattr(ExtendedKalmanFilter, "forward", _failing_once(calls))
    return calls


def _failing_once(calls: list[None]):
    """:meth:`ExtendedKalmanFilter.forward`, raising at its second call with gradients."""
    from torchekf.errors import FilterDivergenceError

    forward = ExtendedKalmanFilter.forward

    def failing_once(self, *a, **k):
        if torch.is_grad_enabled():
            calls.append(None)
            if len(calls) == 2:
                raise FilterDivergenceError("I + GᵀG", [3], 16, False, step=7)
        return forward(self, *a, **k)

    return failing_once


class _DivergesOnRank(Callback):
    """For a fit in another process (``--trainer.callbacks+=helpers.<subclass>``, this
    directory on PYTHONPATH): on rank ``rank`` only, :meth:`ExtendedKalmanFilter.forward`
    becomes the subclass's :meth:`failing_forward`."""

    def __init__(self, rank: int = 0) -> None:
        self.rank = rank

    def failing_forward(self):
        raise NotImplementedError

    def setup(self, trainer, pl_module, stage: str) -> None:
        if trainer.global_rank == self.rank:
            ExtendedKalmanFilter.forward = self.failing_forward()


class FirstTrialDiverges(_DivergesOnRank):
    """The fit's first line-search trial raises FilterDivergenceError
    (:func:`first_trial_diverges`)."""

    def failing_forward(self):
        return _failing_once([])


def _failing_held_out():
    """:meth:`ExtendedKalmanFilter.forward`, raising at every call without gradients
    (a held-out pass) as a filter whose update lost definiteness does."""
    from torchekf.errors import FilterDivergenceError

    forward = ExtendedKalmanFilter.forward

    def failing(self, *a, **k):
        if not torch.is_grad_enabled():
            raise FilterDivergenceError("the predicted covariance P", [1], 8, False, step=5)
        return forward(self, *a, **k)

    return failing


class HeldOutDiverges(_DivergesOnRank):
    """Every held-out pass of the filter raises FilterDivergenceError
    (:func:`_failing_held_out`)."""

    def failing_forward(self):
        return _failing_held_out()
