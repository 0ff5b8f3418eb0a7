"""The YADE engine in real YADE (Debian 2023.02a): our biaxial scene (small) and a user-style 3D script."""
import json

import numpy as np
import pytest

from reftri.io.vtu import read_csv, read_pvd
from conftest import ROOT, run_yade

pytestmark = pytest.mark.yade


@pytest.fixture(scope="module")
def small_biaxial(tmp_path_factory):
    out = tmp_path_factory.mktemp("yade_biaxial")
    p = run_yade(ROOT / "yade_scripts" / "biaxial.py", "--n", "400", "--strain", "0.03", "--outputs", "12",
                 "--count", "800", "--persistent-count", "300", "--persistent-vtu-every", "1", "--out", str(out),
                 timeout=900)
    assert p.returncode == 0, p.stdout[-3000:] + p.stderr[-3000:]
    return out, p


def test_biaxial_writes_valid_series(small_biaxial):
    import pyvista as pv

    out, _ = small_biaxial
    entries = read_pvd(out / "reftri.pvd")
    assert len(entries) >= 12
    times = [t for t, _ in entries]
    assert times == sorted(times)
    mesh = pv.read(entries[-1][1])
    assert set(np.unique(mesh.celltypes)) == {pv.CellType.TRIANGLE}
    for name in ("L", "D", "W", "tr_L", "gdot_max", "theta", "quality", "flag", "simplex_id"):
        assert name in mesh.cell_data.keys(), name
    persistent = read_pvd(out / "persistent" / "reftri.pvd")
    assert len(persistent) == len(entries)
    pmesh = pv.read(persistent[-1][1])
    for name in ("int_tr_L", "int_D", "gamma_max", "born"):
        assert name in pmesh.cell_data.keys(), name
    # persistent triangles keep their particles: most ids of the first step are still there at the end
    first = pv.read(persistent[0][1])
    keep = np.isin(pmesh.cell_data["simplex_id"], first.cell_data["simplex_id"]).mean()
    assert keep > 0.8
    for name in ("id", "radius", "velocity", "coordination"):
        assert name in mesh.point_data.keys(), name
    assert mesh.cell_data["L"].shape[1] == 9
    assert np.all(mesh.points[:, 2] == 0)
    s = json.loads((out / "summary.json").read_text())
    assert s["n_steps"] >= 12 and s["engine_errors"] == 0
    assert (out / "boundary.csv").exists()
    # the default grains are clumps of 3 disks: one particle (and VTU point) per clump, at its centre
    assert s["scene"]["n_clumps"] == 400 and s["scene"]["n_disks"] == 1200
    assert len(np.unique(mesh.point_data["id"])) == 400


def test_biaxial_mean_d22_follows_boundary_estimate(small_biaxial):
    out, _ = small_biaxial
    c = read_csv(out / "stats.csv")
    sel = (c["axial_strain"] > 0.01) & np.isfinite(c["D22_bc"])
    assert sel.sum() >= 5
    r = c["middle_D22_mean"][sel] / c["D22_bc"][sel]
    # 400 disks: the specimen is only ~6 edges tall, and triangles cannot reach the half-particle layers
    # at the platens, which move rigidly (D22 ~ 0): the mean reads a few percent to ~15% high here; the
    # default 3,000-disk scene is validated to 5% in the table.
    assert abs(np.median(r) - 1) < 0.20, r
    assert np.all(c["D22_bc"][sel] < 0)
    # the post-stratified area mean gives those layers their share (stats.area_summary)
    ra = c["middle_D22_area_mean"][sel] / c["D22_bc"][sel]
    assert abs(np.median(ra) - 1) < 0.10, ra


def test_engine_in_a_user_script_3d(tmp_path):
    import pyvista as pv

    out = tmp_path / "user"
    p = run_yade(ROOT / "tests" / "yade_scenes" / "user_box3d.py", str(out), timeout=600)
    assert p.returncode == 0, p.stdout[-3000:] + p.stderr[-3000:]
    assert "USER_BOX3D_DONE" in p.stdout
    entries = read_pvd(out / "reftri.pvd")
    assert len(entries) == 10  # iterPeriod 200 over 2 x 1000 iterations, from iteration 0
    mesh = pv.read(entries[-1][1])
    assert set(np.unique(mesh.celltypes)) == {pv.CellType.TETRA}
    assert "plane_normal" in mesh.cell_data.keys()
    # facets, the wall plate and clump members are not particles; the clump counts once, at its centre
    ids = mesh.point_data["id"]
    assert len(ids) == len(np.unique(ids))
    first = pv.read(entries[0][1])
    assert set(ids) != set(first.point_data["id"])  # a body was erased and another added mid-run


# failures (a failed engine or step, on_error='log', signals, a full disk): tests/test_faults_yade.py


def test_validate_reads_the_run(small_biaxial, tmp_path):
    """`reftri validate` on the YADE run: the boundary table, and eq. 14 on a material box from persistent/."""
    from reftri.analysis.validation import boundary_validation, format_table

    out, _ = small_biaxial
    v = boundary_validation(out / "stats.csv")
    assert v["estimator"] == "area" and v["steps"] >= 5 and "plain" in v
    e = v["eq14_region"]
    assert e["simplices_in_region"] > 50 and e["reference_ln_area_ratio"] != 0
    # int tr(L) dt integrates each triangle's own area change (eq. 14 per simplex, eq. 16 increments)
    assert abs(e["simplex_areas_ln_ratio"] - e["area_weighted_int_tr_L"]) < 1e-3 * abs(e["reference_ln_area_ratio"]) + 1e-6
    assert e["ci"][0] <= e["area_weighted_int_tr_L"] <= e["ci"][1]
    assert "material region" in format_table(v)


def test_coordination_numbers_count_real_contacts_of_spheres_and_clumps(tmp_path):
    """Rattler exclusion reads YADE's contact network: a sphere's real interactions (walls included), a
    clump's those of its members; the fast C++ count equals YADE's per-body interactions."""
    script = tmp_path / "coord.py"
    out = tmp_path / "coord.json"
    script.write_text(f"""
import json
import numpy as np
import reftri.yade
from yade import utils
r = 1.0
for i in range(8):
    for j in range(6):  # a square lattice, neighbours 1.98 r apart: 4 contacts inside, fewer at the edges
        O.bodies.append(utils.sphere((1.98 * r * i, 1.98 * r * j, 0), r))
far = O.bodies.append(utils.sphere((100, 100, 0), r))  # a rattler: no contact at all
wall = O.bodies.append(utils.wall((0, -0.99 * r, 0), axis=1))  # touches the bottom row
clump, members = O.bodies.appendClumped([utils.sphere((1.98 * r * 8, 0, 0), r), utils.sphere((1.98 * r * 8, 1.98 * r, 0), r)])
O.bodies.erase(3)
O.engines = [ForceResetter(), InsertionSortCollider([Bo1_Sphere_Aabb(), Bo1_Wall_Aabb()]),
             InteractionLoop([Ig2_Sphere_Sphere_ScGeom(), Ig2_Wall_Sphere_ScGeom()], [Ip2_FrictMat_FrictMat_FrictPhys()],
                             [Law2_ScGeom_FrictPhys_CundallStrack()]), NewtonIntegrator(damping=0.9)]
O.dt = 1e-8
O.engines += [reftri.yade.engine(iterPeriod=1, edge_length=4.0, count=10, out={str(tmp_path / 'run')!r})]
O.run(2, True)
h = reftri.yade.hook()
f = h.frame()
expect = []
for i in f.ids:
    b = O.bodies[int(i)]
    bodies = [O.bodies[m] for m in b.shape.members.keys()] if b.isClump else [b]
    expect.append(sum(1 for m in bodies for it in m.intrs() if it.isReal))
json.dump({{"ids": f.ids.tolist(), "coordination": f.extra["coordination"].tolist(), "expect": expect,
           "far": far, "clump": clump, "members": list(members)}}, open({str(out)!r}, "w"))
reftri.yade.close()
""")
    p = run_yade(script, timeout=300)
    assert p.returncode == 0, p.stdout[-3000:] + p.stderr[-3000:]
    d = json.loads(out.read_text())
    ids, coord = d["ids"], dict(zip(d["ids"], d["coordination"]))
    assert d["coordination"] == d["expect"]
    assert 3 not in ids and d["clump"] in ids and not set(d["members"]) & set(ids)
    assert coord[d["far"]] == 0
    assert coord[d["clump"]] == 3  # each member touches one sphere of the right column, the lower one the wall
    assert coord[0] == 3  # corner of the lattice: two neighbours and the wall
    assert coord[6 + 1] == 4  # an inner sphere


def test_biaxial_disks_small(tmp_path):
    """The disk packing (--grains disks), the scene's other grain shape: valid series, D22 near the boundary value."""
    import pyvista as pv

    out = tmp_path / "disks"
    p = run_yade(ROOT / "yade_scripts" / "biaxial.py", "--grains", "disks", "--n", "300", "--strain", "0.02",
                 "--outputs", "8", "--count", "600", "--persistent-count", "0", "--out", str(out), timeout=900)
    assert p.returncode == 0, p.stdout[-3000:] + p.stderr[-3000:]
    s = json.loads((out / "summary.json").read_text())
    assert s["scene"]["n_disks"] == 300 and s["scene"]["n_clumps"] == 0
    mesh = pv.read(read_pvd(out / "reftri.pvd")[-1][1])
    assert set(np.unique(mesh.celltypes)) == {pv.CellType.TRIANGLE}
    assert len(np.unique(mesh.point_data["id"])) == 300  # every disk is a particle
    c = read_csv(out / "stats.csv")
    sel = c["axial_strain"] > 0.005
    r = c["middle_D22_area_mean"][sel] / c["D22_bc"][sel]
    assert abs(np.median(r) - 1) < 0.15, r


def test_triaxial3d_small(tmp_path):
    """The 3D scene (six walls, TriaxialStressController), small: tetrahedra, and the middle region's mean D22
    and D11 against the wall-gap rates of the same rows."""
    import pyvista as pv

    out = tmp_path / "tri"
    p = run_yade(ROOT / "yade_scripts" / "triaxial3d.py", "--n", "300", "--strain", "0.02", "--period", "100",
                 "--count", "500", "--out", str(out), timeout=600)
    assert p.returncode == 0, p.stdout[-3000:] + p.stderr[-3000:]
    s = json.loads((out / "summary.json").read_text())
    assert s["scene"]["n_spheres"] == 300 and s["n_steps"] >= 20 and s["engine_errors"] == 0
    mesh = pv.read(read_pvd(out / "reftri.pvd")[-1][1])
    assert set(np.unique(mesh.celltypes)) == {pv.CellType.TETRA}
    assert len(np.unique(mesh.point_data["id"])) <= 300  # spheres only: the six walls are not particles
    c = read_csv(out / "stats.csv")
    sel = c["axial_strain"] > 0.003
    assert sel.sum() >= 10 and np.all(c["D22_bc"][sel] < 0) and np.all(c["D11_bc"][sel] > 0)
    r22 = c["middle_D22_mean"][sel] / c["D22_bc"][sel]
    assert abs(np.median(r22) - 1) < 0.15, r22
    # lateral: the walls hold the stress, the specimen bulges out; noisier (smaller rates)
    r11 = c["middle_D11_mean"][sel] / c["D11_bc"][sel]
    assert abs(np.median(r11) - 1) < 0.5, r11
    assert "middle_D33_mean" in c
