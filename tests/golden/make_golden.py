"""Write the golden filter outputs that pin the library's behaviour across refactors.

For every config in ``configs/`` (its ``model.filter``: the learnable initial values) and
for the extra scenarios below (every built-in sensor with its calibration learnable),
a small fixed data set is simulated with the config's true filter, and the filter is run
with both update forms. Stored per scenario in ``tests/data/golden/<name>.safetensors``:

* the simulated data (``data.*``): states, measurements, masks, initial belief;
* per form ``<form>.mean``, ``<form>.cov``, ``<form>.log_likelihood``, ``<form>.nis``;
* ``<form>.grad.<parameter>``: ∂(Σ log-likelihood)/∂θ for every learnable parameter.

``tests/test_golden.py`` rebuilds everything from the specs and compares to 1e-12.
Run from the repository root: ``python tests/golden/make_golden.py [NAME ...]`` (all
scenarios, or the named ones: a new config gets its file without touching the others).
Regenerate only on purpose (a deliberate change of behaviour), never to make a failing
test pass.
"""

from __future__ import annotations

import sys
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT / "tests"))

from golden.scenarios import SCENARIOS, golden_path  # noqa: E402
from torchekf.io import run_on_data  # noqa: E402
from torchekf.sim import simulate_from_spec  # noqa: E402
from torchekf.spec import build_filter  # noqa: E402

FORMS = ("information", "covariance")


def run(ekf, data, form: str) -> dict[str, torch.Tensor]:
    ekf.zero_grad()
    result = run_on_data(ekf, data, return_innovations=False, update_form=form)
    result.log_likelihood.sum().backward()
    out = {
        f"{form}.mean": result.mean,
        f"{form}.cov": result.cov,
        f"{form}.log_likelihood": result.log_likelihood,
        f"{form}.nis": result.nis,
    }
    for name, p in ekf.named_parameters():
        if p.requires_grad:
            out[f"{form}.grad.{name}"] = p.grad.clone()
    return out


def golden_for(spec: dict, sim: dict) -> dict[str, torch.Tensor]:
    data, _ = simulate_from_spec(sim, base_dir=ROOT / "configs")
    ekf = build_filter(spec, base_dir=ROOT / "configs", dtype=torch.float64)
    out = {f"data.{k}": v for k, v in data.items()}
    for form in FORMS:
        out.update(run(ekf, data, form))
    return {k: v.detach().contiguous() for k, v in out.items()}


def main() -> None:
    from safetensors.torch import save_file

    torch.set_default_dtype(torch.float64)
    wanted = set(sys.argv[1:])
    for name, (spec, sim) in SCENARIOS().items():
        if wanted and name not in wanted:
            continue
        tensors = golden_for(spec, sim)
        path = golden_path(name)
        path.parent.mkdir(parents=True, exist_ok=True)
        save_file(tensors, str(path))
        print(f"wrote {path.relative_to(ROOT)}: {len(tensors)} tensors")


if __name__ == "__main__":
    main()
