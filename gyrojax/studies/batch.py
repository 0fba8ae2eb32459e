r"""From a study's points to batched `LoopParams`: one batch per static group.

Each point (a setting × a device) runs as up to three trajectories (`Study.kinds`):
`main` (tone and integrator on, zero rate), `off` (tone and integrator off, φ0 held at
`predicted_fixed_point_deg`, same noise key: the ARW penalty) and `rated` (`main` at the
study's applied rate: the scale factor). A setting's controller is designed once for the
nominal device (`setting_design`); noise keys depend on the device only.
`group_trajectories` stacks one static group leaf by leaf, leaving shared leaves
unbatched (`Trajectories.batched` says which are).

Public names: `Trajectories`, `study_config`, `setting_design`,
`predicted_fixed_point_deg`, `group_trajectories`, `take`. docs/design.md §14.
"""

from __future__ import annotations

from typing import NamedTuple

import equinox as eqx
import jax
import numpy as np

from ..analytic import compensator_fixed_point_deg, locked_drive_frequency_hz
from ..calibration import constant_environment, paper_params
from ..loop import LoopConfig, LoopParams, design_controller
from ..params import phase_delay_deg
from .devices import Device, device_table, draw_devices
from .study import STATIC_AXES, Study


class Trajectories(NamedTuple):
    """The trajectories of one static group, stacked (see the module docstring).

    - `config`: the group's static `LoopConfig`.
    - `params`: `LoopParams` whose batched leaves have a leading axis of length `n`.
    - `batched`: per leaf of `params` (flatten order), whether it is batched.
    - `keys`: (n, 2) uint32 noise keys.
    - `setting`, `device`, `kind`: (n,) the grid setting, the device draw and the index
      into `Study.kinds` of each trajectory.
    - `fixed_point_deg`: (n,) the predicted φ0 fixed point of its device and setting.
    - `device_table`: the devices' `DEVICE_FIELDS` (`gyrojax.studies.devices.device_table`).
    """

    config: LoopConfig
    params: LoopParams
    batched: tuple
    keys: np.ndarray
    setting: np.ndarray
    device: np.ndarray
    kind: np.ndarray
    fixed_point_deg: np.ndarray
    device_table: dict

    @property
    def n(self) -> int:
        return len(self.setting)


def study_config(study: Study, static: dict) -> LoopConfig:
    """The `LoopConfig` of a static group (`static`: its LPF fields)."""
    return LoopConfig(
        sample_rate_hz=study.sample_rate_hz,
        duration_s=study.duration_s,
        decimation=study.decimation,
        noise=study.noise,
        adc_bits=study.adc_bits,
        compensation=True,
        time_varying_plant=study.time_varying_plant,
        **static,
    )


def setting_design(study: Study, setting: dict) -> dict:
    """`design_controller` keywords of a setting: the study's fixed ones, then its axes."""
    design = dict(study.design)
    design.update({k: v for k, v in setting.items() if k not in STATIC_AXES})
    return design


def predicted_fixed_point_deg(device: Device, reference_offset_hz: float, fs: float) -> float:
    r"""φ0 where the compensator settles for `device` (Eqs. 25–30 at the lock it causes).

    The PLL locks where $\varphi_e(f_d) + c - \varphi_0$ puts the resonator at
    $-90^\circ$ (Eq. 8), and the fixed point is $\varphi_e(f_r) + \varepsilon + c$ at that
    $f_d$ (`compensator_fixed_point_deg`, $c$ the carrier trim); iterated to a fixed
    point (four passes change it by < 1e-12°).
    """
    r, el = device.resonator, device.electronics
    fx, Qx = float(r.fx_hz), float(r.Qx)
    tau, trim = float(el.loop_delay_s), float(el.carrier_phase_deg)
    fd, phi0 = fx, float(phase_delay_deg(fx, tau, fs)) + trim
    for _ in range(4):
        phi0 = float(compensator_fixed_point_deg(fd, reference_offset_hz, fx, Qx, tau, fs)) + trim
        fd = float(
            locked_drive_frequency_hz(fx, Qx, float(phase_delay_deg(fd, tau, fs)) + trim - phi0)
        )
    return phi0


def _stack(trees: list) -> tuple:
    """Stack pytrees leaf by leaf; a leaf equal across all stays single. (tree, flags)."""
    flat = [jax.tree.flatten(t) for t in trees]
    treedef = flat[0][1]
    leaves, flags = [], []
    for i in range(len(flat[0][0])):
        vals = [np.asarray(f[0][i]) for f in flat]
        same = all(np.array_equal(vals[0], v) for v in vals[1:])
        leaves.append(vals[0] if same else np.stack(vals))
        flags.append(not same)
    return jax.tree.unflatten(treedef, leaves), tuple(flags)


def group_trajectories(study: Study, static: dict, settings: list[int]) -> Trajectories:
    """Every trajectory of the settings `settings` (grid indices) of one static group."""
    config = study_config(study, static)
    fs = config.sample_rate_hz
    grid = study.settings()
    base = paper_params(config, design=setting_design(study, grid[settings[0]]))
    nominal = Device(base.resonator, base.electronics)
    devices = draw_devices(study, nominal)
    root = jax.random.PRNGKey(study.seed)
    dev_keys = [np.asarray(jax.random.fold_in(root, d)) for d in range(len(devices))]
    rated_env = (
        None
        if study.applied_rate_dps is None
        else constant_environment(rate_dps=study.applied_rate_dps)
    )
    trees, keys, s_idx, d_idx, k_idx, fps = [], [], [], [], [], []
    for si in settings:
        design = setting_design(study, grid[si])
        ctl = design_controller(nominal.resonator, nominal.electronics, config, **design).controller
        offset = float(ctl.reference_offset_hz)
        for d, dev in enumerate(devices):
            fp = predicted_fixed_point_deg(dev, offset, fs)
            for k, kind in enumerate(study.kinds):
                c, env = ctl, base.environment
                if kind == "off":
                    c = eqx.tree_at(
                        lambda c: (c.reference_amplitude, c.comp_ki, c.demod_phase_deg),
                        ctl,
                        (0.0, 0.0, fp),
                    )
                elif kind == "rated":
                    env = rated_env
                trees.append(
                    LoopParams(dev.resonator, dev.electronics, c, env, base.thermal, base.noise)
                )
                keys.append(dev_keys[d])
                s_idx.append(si)
                d_idx.append(d)
                k_idx.append(k)
                fps.append(fp)
    params, flags = _stack(trees)
    return Trajectories(
        config,
        params,
        flags,
        np.stack(keys).astype(np.uint32),
        np.asarray(s_idx),
        np.asarray(d_idx),
        np.asarray(k_idx),
        np.asarray(fps),
        device_table(study, nominal),
    )


def take(tr: Trajectories, index: np.ndarray) -> tuple:
    """(params leaves, keys) of the trajectories `index` (batched leaves sliced)."""
    leaves = jax.tree.leaves(tr.params)
    out = [leaf[index] if b else leaf for leaf, b in zip(leaves, tr.batched, strict=True)]
    return out, tr.keys[index]
