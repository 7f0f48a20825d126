"""Exports in the formats deployed systems read.

========================  ==================================================  ================
format                    files                                               read by
========================  ==================================================  ================
``camera_info``           ``<camera>.yaml`` (stereo: ``_left`` / ``_right``)  ROS camera_info
``opencv``                ``<camera>_opencv.yaml``                            cv2.FileStorage
``robot_localization``    ``robot_localization.yaml`` + ``_notes.yaml``       robot_localization
``tum``                   ``estimate_<b>.tum`` (+ ``truth_<b>.tum``)           evo
========================  ==================================================  ================

:func:`export_files` renders every file first and writes them all only when none
failed, through temporary files renamed on success: an error leaves nothing behind.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path

import torch

from torchekf.checks import staged_outputs
from torchekf.exports.opencv import opencv_files
from torchekf.exports.robot_localization import robot_localization_files
from torchekf.exports.ros import camera_info_files
from torchekf.exports.tum import tum_files

__all__ = ["FORMATS", "render_files", "export_files", "export_params_staged"]

FORMATS = ("camera_info", "opencv", "robot_localization", "tum")


def render_files(
    ekf,
    formats: Sequence[str],
    out_dir: str | Path,
    dt: float,
    data: Mapping[str, torch.Tensor] | None = None,
    sequences: Sequence[int] | None = None,
) -> dict[Path, str]:
    """The text of every file of ``formats`` (path → text), nothing written.

    Args:
        ekf: the filter.
        formats: names from :data:`FORMATS`.
        out_dir: the directory the files go to.
        dt: the step length the filter runs at.
        data: a data dict (:func:`torchekf.io.load_data`), needed by ``tum`` (filtered
            here; its ``states``, when present, are written as ``truth_<b>.tum``).
        sequences: ``tum`` only: the sequences to write (default all).
    """
    unknown = [f for f in formats if f not in FORMATS]
    if unknown:
        raise ValueError(f"unknown export format(s) {unknown}; the formats are {list(FORMATS)}")
    if not formats:
        raise ValueError(f"no export format given; the formats are {list(FORMATS)}")
    out_dir = Path(out_dir)
    files: dict[Path, str] = {}
    for fmt in dict.fromkeys(formats):
        if fmt == "camera_info":
            files.update(camera_info_files(ekf, out_dir))
        elif fmt == "opencv":
            files.update(opencv_files(ekf, out_dir))
        elif fmt == "robot_localization":
            files.update(robot_localization_files(ekf, out_dir, dt))
        else:
            if data is None:
                raise ValueError("format tum needs data to filter (--input data.npz)")
            files.update(_filtered_tum_files(ekf, out_dir, dt, data, sequences))
    return files


def _filtered_tum_files(ekf, out_dir: Path, dt: float, data, sequences) -> dict[Path, str]:
    sensors = [k[5:] for k in data if k.startswith("meas_")]
    batch = data["controls"].shape[0]
    chosen = list(range(batch)) if sequences is None else list(sequences)
    bad = [b for b in chosen if not 0 <= b < batch]
    if bad:
        raise ValueError(f"--sequence {bad} out of range: the data has {batch} sequences")
    with torch.no_grad():
        result = ekf(
            data["controls"][chosen],
            {n: data[f"meas_{n}"][chosen] for n in sensors},
            data["initial_mean"][chosen],
            data["initial_cov"][chosen],
            dt,
            {n: data[f"mask_{n}"][chosen] for n in sensors},
            return_innovations=False,
        )
    states = data["states"][chosen] if "states" in data else None
    return tum_files(ekf.motion, result.mean, dt, out_dir, chosen, states)


def export_files(
    ekf,
    formats: Sequence[str],
    out_dir: str | Path,
    dt: float,
    data: Mapping[str, torch.Tensor] | None = None,
    sequences: Sequence[int] | None = None,
) -> list[Path]:
    """Render (:func:`render_files`) and write the files atomically. Returns their paths."""
    files = render_files(ekf, formats, out_dir, dt, data, sequences)
    paths = list(files)
    with staged_outputs(paths) as temps:
        for tmp, text in zip(temps, files.values()):
            tmp.write_text(text)
    return paths


def export_params_staged(ekf, path: str | Path, dt: float, extra=None) -> tuple[Path, Path]:
    """:func:`torchekf.io.export_params` through temporary files renamed on success, so a
    failure leaves neither ``<stem>.yaml`` nor ``<stem>.safetensors`` half written."""
    from torchekf.io import export_params

    path = Path(path)
    finals = [path.with_suffix(".yaml"), path.with_suffix(".safetensors")]
    with staged_outputs(finals) as temps:
        export_params(ekf, temps[0], dt, extra=extra)
    return finals[0], finals[1]
