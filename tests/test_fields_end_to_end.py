"""The field options (per-particle field_* point data, the VTI grid) end to end from every entry point: the YADE
engine in real YADE, the in-process LIGGGHTS hook on real LIGGGHTS, and the dump post-hook on that run's dumps.

The motions have a known answer: every particle moves with a velocity gradient that jumps across the plane
x = 0 (velocity continuous), L_MINUS for x < 0 and L_PLUS for x > 0, so the field is exact at every particle
and grid node farther from the plane than a simplex and a fallback reach ((2 + SNAP_TOLERANCE) edges). The VTU
and VTI files are read back with pyvista here, outside YADE and LIGGGHTS.
"""
from __future__ import annotations

import json
import subprocess
import sys
import textwrap

import numpy as np
import pytest

from reftri.core.particle_fields import SNAP_TOLERANCE
from reftri.io.vtu import read_pvd
from conftest import ROOT, run_yade

L_MINUS = np.array([[0.0, 0.0, 0.0], [2.0, 0.5, 0.0], [0.0, 0.0, 0.0]])
L_PLUS = np.array([[0.0, 0.0, 0.0], [-1.0, 0.5, 0.0], [0.0, 0.0, 0.0]])
FIELD_ARRAYS = ("field_L", "field_D", "field_W", "field_tr_L", "field_gdot_max", "field_count", "field_outlier",
                "field_valid")


def check_run(out, d, edge, gradient_at, min_far=100):
    """Every VTU of the run: field_* arrays present and consistent, exact away from the plane x = 0, the VTI
    series beside it on the same steps and exact there too. gradient_at(time, mesh, L) -> the exact gradient."""
    import pyvista as pv

    from reftri.core.kinematics import shear_flow

    vtus = read_pvd(out / "reftri.pvd")
    vtis = read_pvd(out / "field.pvd")
    assert len(vtus) == len(vtis) >= 5
    assert [t for t, _ in vtus] == [t for t, _ in vtis]
    reach = (2.0 + SNAP_TOLERANCE) * edge
    for (t, vtu), (_, vti) in zip(vtus, vtis):
        mesh = pv.read(vtu)
        for name in FIELD_ARRAYS + (("field_theta_deg",) if d == 2 else ()):
            assert name in mesh.point_data.keys(), name
        valid = mesh.point_data["field_valid"] == 1
        assert valid.all()
        L = np.asarray(mesh.point_data["field_L"]).reshape(-1, 3, 3)
        np.testing.assert_allclose(np.asarray(mesh.point_data["field_D"]).reshape(-1, 3, 3),
                                   0.5 * (L + L.transpose(0, 2, 1)), atol=1e-12)
        np.testing.assert_allclose(np.asarray(mesh.point_data["field_W"]).reshape(-1, 3, 3),
                                   0.5 * (L - L.transpose(0, 2, 1)), atol=1e-12)
        np.testing.assert_allclose(mesh.point_data["field_tr_L"], np.trace(L, axis1=1, axis2=2), atol=1e-12)
        np.testing.assert_allclose(mesh.point_data["field_gdot_max"], shear_flow(L[:, :d, :d])[0], atol=1e-12)
        x = np.asarray(mesh.points)
        for side, L_side in ((x[:, 0] < -reach, L_MINUS), (x[:, 0] > reach, L_PLUS)):
            assert side.sum() >= min_far
            G = gradient_at(t, mesh, L_side[:d, :d])
            np.testing.assert_allclose(L[side][:, :d, :d], np.broadcast_to(G, (side.sum(), d, d)), atol=1e-9)
        assert (mesh.point_data["field_count"][valid] >= 0).all()
        img = pv.read(vti)
        assert img.n_points == int(np.prod(img.dimensions)) and (img.dimensions[2] == 1) == (d == 2)
        gp = np.asarray(img.points)
        gL = np.asarray(img.point_data["L"]).reshape(-1, 3, 3)
        has = np.asarray(img.point_data["count"]) > 0
        assert has.mean() > 0.5 and np.isnan(gL[~has][:, :d, :d]).all()
        for side, L_side in ((gp[:, 0] < -reach, L_MINUS), (gp[:, 0] > reach, L_PLUS)):
            sel = side & has
            assert sel.sum() >= min_far
            G = gradient_at(t, mesh, L_side[:d, :d])
            np.testing.assert_allclose(gL[sel][:, :d, :d], np.broadcast_to(G, (sel.sum(), d, d)), atol=1e-9)


# ------------------------------------------------------------------------------------------------- YADE
@pytest.mark.yade
@pytest.mark.parametrize("dim", [2, 3])
def test_yade_engine_point_fields_and_grid(tmp_path, dim):
    out = tmp_path / f"yade{dim}"
    p = run_yade(ROOT / "tests" / "yade_scenes" / "field_kinematic.py", str(out), str(dim), timeout=600)
    assert p.returncode == 0, p.stdout[-3000:] + p.stderr[-3000:]
    assert "FIELD_KINEMATIC_DONE" in p.stdout
    k = json.loads((out / "kinematics.json").read_text())
    np.testing.assert_array_equal(k["L_minus"], L_MINUS)
    np.testing.assert_array_equal(k["L_plus"], L_PLUS)
    x0, v0 = np.array(k["x0"]), np.array(k["v0"])

    def gradient_at(t, mesh, L):
        # bodies move at constant velocity: x = x0 + v0 s, so v0 = L (I + L s)^-1 (x - 0) on either side;
        # s from the VTU's own positions (the engine fires after the integrator of its iteration)
        ids = np.asarray(mesh.point_data["id"]).astype(int)
        disp = np.asarray(mesh.points)[:, :dim] - x0[ids]
        s = float(np.sum(disp * v0[ids]) / np.sum(v0[ids] ** 2))
        assert abs(s - (t + k["dt"])) < 1e-9
        return L @ np.linalg.inv(np.eye(dim) + s * L)

    check_run(out, dim, k["edge"], gradient_at, min_far=100)
    summary = json.loads((out / "summary.json").read_text())
    assert summary["engine_errors"] == 0


# ------------------------------------------------------------------------------------------------- LIGGGHTS
KINEMATIC_INPUT = textwrap.dedent("""\
    # a jittered cubic lattice moved by fix move: a velocity gradient that jumps across x = 0
    atom_style    granular
    atom_modify   map array
    boundary      f f f
    newton        off
    communicate   single vel yes
    units         si
    region        box block -0.1 0.1 -0.06 0.06 -0.06 0.06 units box
    create_box    1 box
    neighbor      0.001 bin
    neigh_modify  delay 0
    lattice       sc 0.01
    region        lat block -0.07 0.065 -0.035 0.03 -0.035 0.03 units box
    create_atoms  1 region lat
    displace_atoms all random 0.002 0.002 0.002 15485863 units box
    set           group all diameter 0.004
    set           group all density 2500
    pair_style    gran model hertz tangential history
    pair_coeff    * *
    fix m1 all property/global youngsModulus peratomtype 1e7
    fix m2 all property/global poissonsRatio peratomtype 0.3
    fix m3 all property/global coefficientRestitution peratomtypepair 1 0.5
    fix m4 all property/global coefficientFriction peratomtypepair 1 0.5
    timestep      1e-4
    variable      vx atom 0.0
    variable      vy atom (x<0)*2.0*x-(x>=0)*1.0*x+0.5*y
    variable      vz atom 0.0
    velocity      all set v_vx v_vy v_vz units box
    fix           kin all move variable NULL NULL NULL v_vx v_vy v_vz
    dump          d all custom 40 ${dumpdir}/dump.*.liggghts id type x y z vx vy vz radius
    dump_modify   d format "%d %d %.17g %.17g %.17g %.17g %.17g %.17g %.17g"
    thermo        100
    run           200
    """)
LIGGGHTS_DT = 1e-4
FIELD_FLAGS = ("--count", "60", "--edge-length", "0.015", "--min-contacts", "0", "--point-fields",
               "--field-grid", "0.5", "--seed", "2")


def liggghts_gradient_at(t, mesh, L):
    # fix move variable: v = L x at the start of each step, then x += v dt; the gathered v goes with the
    # positions one step earlier: v = L (I + L dt)^-1 x. At step 0 `velocity set` gave v = L x itself.
    return L if t == 0 else L @ np.linalg.inv(np.eye(3) + LIGGGHTS_DT * L)


@pytest.fixture(scope="module")
def liggghts_kinematic(tmp_path_factory):
    from reftri.sim.liggghts_lib import library_available

    if not library_available():
        pytest.skip("LIGGGHTS shared library libliggghts.so.3 not installed (Debian package 'liggghts')")
    base = tmp_path_factory.mktemp("lig_fields")
    (base / "kin.in").write_text(KINEMATIC_INPUT)
    (base / "dumps").mkdir()
    p = subprocess.run([sys.executable, "-m", "reftri", "liggghts", str(base / "kin.in"), "--out", str(base / "run"),
                        "--var", "dumpdir", str(base / "dumps"), "--every", "40", *FIELD_FLAGS],
                       capture_output=True, text=True, timeout=600, cwd=base)
    assert p.returncode == 0, p.stdout[-3000:] + p.stderr[-3000:]
    return base


@pytest.mark.liggghts
def test_liggghts_hook_point_fields_and_grid(liggghts_kinematic):
    check_run(liggghts_kinematic / "run", 3, 0.015, liggghts_gradient_at, min_far=100)


@pytest.mark.liggghts
def test_dump_post_hook_point_fields_and_grid(liggghts_kinematic, tmp_path):
    dumps = sorted((liggghts_kinematic / "dumps").glob("dump.*.liggghts"))
    assert len(dumps) == 6
    p = subprocess.run([sys.executable, "-m", "reftri", "dumps", str(liggghts_kinematic / "dumps" / "dump.*.liggghts"),
                        "--out", str(tmp_path / "post"), *FIELD_FLAGS], capture_output=True, text=True, timeout=600)
    assert p.returncode == 0, p.stdout[-3000:] + p.stderr[-3000:]
    check_run(tmp_path / "post", 3, 0.015, liggghts_gradient_at, min_far=100)
