"""Run a scene in LAMMPS (optional; Debian package ``lammps``, binary ``lmp``).

Mapping (see docs/lammps.md): ``pair_style granular`` with the ``hertz``
normal model computes ``F = k_n sqrt(R_eff delta) delta``, so our prefactor
``A_ij = 4/3 sqrt(R_eff) E*_ij`` maps to ``k_n = A_ij / sqrt(R_eff) = 4/3 E*_ij``
(Pa, independent of the radii). Every pair of atom types gets an explicit
``pair_coeff`` (automatic mixing of unlike pairs silently becomes a linear
spring in the 2021 build); the mandatory tangential model is
``linear_nohistory`` with zero coefficients, the damping ``velocity`` with a
zero coefficient; ``comm_modify vel yes``. LAMMPS reports zero potential
energy for this pair style, so energies are computed here from the dumped
positions (written with 17 significant digits).

LAMMPS has exact geometry (contacts follow the motion and are detected
dynamically): compare it with ``hertz_sphere_exact`` scenes, without walls.
2-D scenes run with ``dimension 2`` and ``fix enforce2d`` (z periodic, one
slab); 3-D scenes with ``dimension 3``, a fixed 3-D box and no ``enforce2d``.
Integration is velocity Verlet (``fix nve/sphere``), the same scheme as our
``verlet`` integrator, so at the same ``dt`` the two agree to round-off
wherever the contact sets agree.
"""
from __future__ import annotations

import os
import re
import resource
import shutil
import subprocess
import tempfile
import time
from dataclasses import dataclass

import numpy as np

from topopt_gran.errors import InputError
from topopt_gran.solve.assembly import System


def lammps_binary() -> str | None:
    """Path of ``lmp`` (or ``$TOPOPT_GRAN_LMP``), or None when LAMMPS is not installed."""
    return os.environ.get("TOPOPT_GRAN_LMP") or shutil.which("lmp")


def estar(E1, nu1, E2, nu2):
    return 1.0 / ((1.0 - nu1**2) / E1 + (1.0 - nu2**2) / E2)


@dataclass
class LammpsRun:
    t: np.ndarray  # (n_frames,)
    x: np.ndarray  # (n_frames, n, d) positions
    v: np.ndarray  # (n_frames, n, d) velocities
    f: np.ndarray  # (n_frames, n, d) forces
    mass: np.ndarray  # (n,) masses as LAMMPS computed them
    loop_time_s: float  # LAMMPS "Loop time" (time stepping only)
    wall_time_s: float  # whole process
    cpu_time_s: float  # CPU time of the whole LAMMPS process (user + system)
    steps: int
    input: str  # the input script


def _types(props):
    """Atom type of each particle: one type per distinct (E, nu)."""
    keys = list(zip(np.round(props.E, 6), np.round(props.nu, 12)))
    uniq = sorted(set(keys))
    index = {k: i + 1 for i, k in enumerate(uniq)}
    return np.array([index[k] for k in keys]), uniq


AXES = "xyz"


def _check_scene(scene) -> int:
    """The scene's dimension, after refusing what the export cannot map."""
    if scene.dim not in (2, 3):
        raise InputError(f"the LAMMPS export handles 2-D and 3-D scenes; this one has dimension {scene.dim}")
    if any(g.kind == "hertz_wall" and len(g) for g in scene.elements.values()):
        raise InputError("the LAMMPS cross-check is for scenes without walls (build with walls=False, "
                         "or walls=() for a 3-D packing)")
    return scene.dim


def _data_file(scene, p, types, n_types: int) -> str:
    """The ``data.gran`` text: box (padded by 4 radii), spheres (diameter, density, position), velocities."""
    d = scene.dim
    pad = 4.0 * p.R.max()
    lo, hi = scene.X.min(axis=0) - pad, scene.X.max(axis=0) + pad
    if d == 2:  # one periodic slab in z
        lo, hi = np.append(lo, -pad), np.append(hi, pad)
    X = np.hstack([scene.X, np.zeros((scene.n, 3 - d))])
    V = np.hstack([scene.velocity0, np.zeros((scene.n, 3 - d))])
    lines = ["topopt_gran scene", "", f"{scene.n} atoms", f"{n_types} atom types", ""]
    lines += [f"{lo[a]:.17g} {hi[a]:.17g} {c}lo {c}hi" for a, c in enumerate(AXES)]
    lines += ["", "Atoms # sphere", ""]
    lines += [f"{i + 1} {types[i]} {2 * p.R[i]:.17g} {p.rho[i]:.17g} " + " ".join(f"{c:.17g}" for c in X[i])
              for i in range(scene.n)]
    lines += ["", "Velocities", ""]
    lines += [f"{i + 1} " + " ".join(f"{c:.17g}" for c in V[i]) + " 0 0 0" for i in range(scene.n)]
    return "\n".join(lines) + "\n"


def write_input(scene, t_end: float, dt: float, every: int, workdir: str, props=None,
                dump: bool = True) -> str:
    """Write ``data.gran`` and ``in.gran`` for ``scene`` (2-D or 3-D) into ``workdir``; return the input text."""
    d = _check_scene(scene)
    p = props if props is not None else scene.props
    types, uniq = _types(p)
    with open(os.path.join(workdir, "data.gran"), "w") as fh:
        fh.write(_data_file(scene, p, types, len(uniq)))

    steps = int(round(t_end / dt))
    inp = ["units si", f"dimension {d}", "boundary f f p" if d == 2 else "boundary f f f", "atom_style sphere",
           "atom_modify map array", "comm_modify vel yes", "newton off", "read_data data.gran",
           f"neighbor {0.05 * p.R.min():.6g} bin", "neigh_modify delay 0 every 1 check yes",
           "pair_style granular"]
    for a in range(len(uniq)):
        for b in range(a, len(uniq)):
            (Ea, nua), (Eb, nub) = uniq[a], uniq[b]
            kn = 4.0 / 3.0 * estar(Ea, nua, Eb, nub)
            inp.append(f"pair_coeff {a + 1} {b + 1} hertz {kn:.17g} 0.0 "
                       f"tangential linear_nohistory 0.0 0.0 damping velocity")
    inp.append("fix integ all nve/sphere")
    if d == 2:
        inp.append("fix twod all enforce2d")
    inp += [f"timestep {dt:.17g}", "thermo_style custom step time ke", f"thermo {max(steps, 1)}"]
    if dump:
        cols = " ".join(f"{q}{c}" for q in ("", "v", "f") for c in AXES[:d])
        inp += [f"dump d all custom {every} dump.gran id mass {cols}",
                "dump_modify d sort id format float %.17g"]
    inp.append(f"run {steps}")
    text = "\n".join(inp) + "\n"
    with open(os.path.join(workdir, "in.gran"), "w") as fh:
        fh.write(text)
    return text


def read_dump(path: str, n: int):
    """Frames of a ``dump custom id mass x y [z] vx vy [vz] fx fy [fz]`` file (sorted by id)."""
    steps, frames = [], []
    with open(path) as fh:
        lines = fh.read().split("\n")
    k = 0
    while k < len(lines):
        if lines[k].startswith("ITEM: TIMESTEP"):
            steps.append(int(lines[k + 1]))
            k += 2
        elif lines[k].startswith("ITEM: ATOMS"):
            block = np.loadtxt(lines[k + 1:k + 1 + n], ndmin=2)
            frames.append(block)
            k += 1 + n
        else:
            k += 1
    arr = np.array(frames)  # (n_frames, n, 2 + 3 d)
    return np.array(steps), arr


def run_lammps(scene, t_end: float, dt: float, every: int = 1, props=None, dump: bool = True,
               workdir: str | None = None, binary: str | None = None) -> LammpsRun:
    """Run ``scene`` in LAMMPS with velocity Verlet at ``dt``; dump every ``every`` steps."""
    lmp = binary or lammps_binary()
    if lmp is None:
        raise InputError("LAMMPS is not installed (no 'lmp' on PATH): apt-get install lammps, "
                         "or set TOPOPT_GRAN_LMP to the binary")
    own = workdir is None
    wd = tempfile.mkdtemp(prefix="topopt_gran_lmp_") if own else workdir
    try:
        text = write_input(scene, t_end, dt, every, wd, props, dump)
        r0 = resource.getrusage(resource.RUSAGE_CHILDREN)
        t0 = time.perf_counter()
        proc = subprocess.run([lmp, "-in", "in.gran", "-log", "log.gran", "-screen", "none", "-nocite"],
                              cwd=wd, capture_output=True, text=True)
        wall = time.perf_counter() - t0
        r1 = resource.getrusage(resource.RUSAGE_CHILDREN)
        cpu = (r1.ru_utime - r0.ru_utime) + (r1.ru_stime - r0.ru_stime)
        log = open(os.path.join(wd, "log.gran")).read() if os.path.exists(os.path.join(wd, "log.gran")) else ""
        if proc.returncode != 0 or "ERROR" in log:
            err = [ln for ln in (log + proc.stdout + proc.stderr).splitlines() if "ERROR" in ln]
            raise RuntimeError(f"LAMMPS failed ({proc.returncode}): {err[:3] or proc.stderr[-500:]}")
        m = re.search(r"Loop time of ([0-9.eE+-]+)", log)
        loop = float(m.group(1)) if m else float("nan")
        steps = int(round(t_end / dt))
        if dump:
            st, arr = read_dump(os.path.join(wd, "dump.gran"), scene.n)
            t = st * dt
            mass = arr[0, :, 1]
            d = scene.dim
            x, v, f = (arr[:, :, 2 + k * d:2 + (k + 1) * d] for k in range(3))
        else:
            t = np.zeros(0)
            mass = np.zeros(scene.n)
            x = v = f = np.zeros((0, scene.n, scene.dim))
        return LammpsRun(t, x, v, f, mass, loop, wall, cpu, steps, text)
    finally:
        if own:
            shutil.rmtree(wd, ignore_errors=True)


def hertz_state(scene, x, props=None):
    """Contact forces and Hertz potential of the scene's contact pairs at positions ``x`` ``(n, d)``.

    Uses every touching pair of the scene's contact group (the contact set of
    the scenes compared here does not change: no new contacts form).
    """
    p = props if props is not None else scene.props
    g = scene.elements["contacts"]
    i, j = g.nodes[:, 0], g.nodes[:, 1]
    A = System(scene, p).group("contacts").params[:, 0]
    L = np.linalg.norm(x[j] - x[i], axis=1)
    dl = np.maximum(p.R[i] + p.R[j] + g.data["delta0"] - L, 0.0)
    return A * dl**1.5, 0.4 * A * dl**2.5
