"""Loading the SDF model: the committed file, bad files, bad parameters, the wheel."""

from __future__ import annotations

import importlib.util
import json
import os
import re
import subprocess
import sys
import sysconfig
from pathlib import Path

import numpy as np
import pytest

import mami_drake
from mami_drake import AddMamiPlant, ClosureError, MamiModel, MechanismGeometry, ModelError, ModelParameters
from mami_drake.mechanisms.parallel.sdf import default_model_path, models_dir

REPO = Path(__file__).resolve().parents[1]


def _load_generator():
    """tools/generate_model.py imported by path (tools/ is not a package)."""
    spec = importlib.util.spec_from_file_location("generate_model", REPO / "tools" / "generate_model.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


# --------------------------------------------------------------- the committed file
def test_committed_sdf_is_generator_output():
    gen = _load_generator()
    committed = (REPO / "models" / "mami_parallel.sdf").read_text()
    assert committed == gen.build_sdf(MechanismGeometry()), (
        "models/mami_parallel.sdf differs from tools/generate_model.py's output: rerun the script"
    )


def test_committed_plate_mesh_is_generator_output():
    gen = _load_generator()
    committed = (REPO / "models" / "plate.obj").read_text()
    assert committed == gen.build_plate_obj(MechanismGeometry())


def test_model_shape(model):
    mami = model.mami
    plant = model.plant
    assert plant.num_positions() == 10 and plant.num_velocities() == 10
    assert plant.num_actuators() == 6
    assert len(mami.ball_constraints) == 2
    # The plant's actuators are the paper's phi_1..phi_6 = (l1, s1, l2, s2, l3, s3).
    np.testing.assert_array_equal(mami.actuator_phi_indices(), [0, 3, 1, 4, 2, 5])
    # The paper's phi_1..phi_6 alternate large and small joints leg by leg (section 3.4):
    # phi_{2k-1} is leg k's large joint, phi_{2k} its small one; derived from the joint names.
    names = [j.name() for j in mami.actuated_joints]
    paper = [names.index(f"leg{k}_{kind}_joint") for k in (1, 2, 3) for kind in ("large", "small")]
    np.testing.assert_array_equal(mami.paper_phi_indices(), paper)
    assert model.phi_labels == ("phi_1", "phi_3", "phi_5", "phi_2", "phi_4", "phi_6")
    for k, joint in enumerate(mami.small_joints):
        # Micro range +-0.5 rad (MechanismGeometry.small_joint_limit), exact from the SDF.
        assert joint.position_lower_limits()[0] == -0.5, k
        assert joint.position_upper_limits()[0] == 0.5, k
    for joint in mami.large_joints + mami.elbow_joints + (mami.vertex_joint,):
        assert np.isinf(joint.position_upper_limits()[0])
    # Masses of section 3.4 (20 kg large links, 5 kg small links, 30 kg plate).
    ctx = plant.CreateDefaultContext()
    assert plant.CalcTotalMass(ctx) == pytest.approx(3 * (2 * 20 + 5) + 30, rel=1e-15)
    assert model.plate_mass == 30.0


def test_models_dir_from_checkout():
    assert models_dir() == REPO / "models"
    assert default_model_path() == REPO / "models" / "mami_parallel.sdf"
    assert (models_dir() / "package.xml").is_file()


# ------------------------------------------------------------------ bad model files
def _sdf_text() -> str:
    return default_model_path().read_text()


def _write(tmp_path: Path, text: str, name: str = "broken.sdf") -> Path:
    path = tmp_path / name
    path.write_text(text)
    return path


def _remove_element(text: str, pattern: str) -> str:
    new, n = re.subn(pattern, "", text, count=1, flags=re.DOTALL)
    assert n == 1, pattern
    return new


def test_missing_model_file(tmp_path):
    path = tmp_path / "nowhere.sdf"
    with pytest.raises(ModelError, match="not found") as info:
        AddMamiPlant(None, model_path=path)
    assert str(path) in str(info.value)


def test_model_error_is_value_error():
    assert issubclass(ModelError, ValueError)


def test_malformed_xml(tmp_path):
    text = _sdf_text()
    path = _write(tmp_path, text[: len(text) // 2])  # truncated mid-element
    with pytest.raises(ModelError, match="malformed") as info:
        AddMamiPlant(None, model_path=path)
    assert str(path) in str(info.value)


def test_xml_without_model(tmp_path):
    path = _write(tmp_path, '<?xml version="1.0"?>\n<sdf version="1.9"></sdf>\n')
    with pytest.raises(ModelError, match="no <model>") as info:
        AddMamiPlant(None, model_path=path)
    assert str(path) in str(info.value)


@pytest.mark.parametrize("name", ["leg2_elbow_joint", "leg1_vertex_joint", "leg3_small_joint"])
def test_sdf_with_missing_joint(tmp_path, name):
    text = _remove_element(_sdf_text(), rf'    <joint name="{name}".*?</joint>\n')
    path = _write(tmp_path, text)
    with pytest.raises(ModelError, match=name) as info:
        AddMamiPlant(None, model_path=path)
    assert str(path) in str(info.value)


def test_sdf_with_prismatic_joint(tmp_path):
    text = _sdf_text().replace('<joint name="leg2_elbow_joint" type="revolute">',
                               '<joint name="leg2_elbow_joint" type="prismatic">')
    path = _write(tmp_path, text)
    with pytest.raises(ModelError, match="leg2_elbow_joint' must be revolute"):
        AddMamiPlant(None, model_path=path)


@pytest.mark.parametrize(
    "bad_vector",
    ["0.05 0", "0.05 0 0 0", "0.05 zero 0", "0.05 nan 0", ""],
)
def test_ball_constraint_with_bad_vector(tmp_path, bad_vector):
    text = _sdf_text()
    good = "<drake:ball_constraint_p_AP>0.05 0 0</drake:ball_constraint_p_AP>"
    assert text.count(good) == 2
    bad = f"<drake:ball_constraint_p_AP>{bad_vector}</drake:ball_constraint_p_AP>"
    path = _write(tmp_path, text.replace(good, bad, 1))
    with pytest.raises(ModelError, match="ball_constraint_p_AP") as info:
        AddMamiPlant(None, model_path=path)
    assert str(path) in str(info.value)


def test_ball_constraint_on_wrong_point(tmp_path):
    """A well-formed constraint that does not join tip 2 to vertex 2 is refused."""
    good = "<drake:ball_constraint_p_AP>0.05 0 0</drake:ball_constraint_p_AP>"
    path = _write(tmp_path, _sdf_text().replace(good, good.replace("0.05 0 0", "0.04 0 0"), 1))
    with pytest.raises(ModelError, match="ball constraint 1 must join frame 'leg2_tip'"):
        AddMamiPlant(None, model_path=path)


def test_missing_ball_constraint(tmp_path):
    text = _remove_element(_sdf_text(), r"    <drake:ball_constraint>.*?</drake:ball_constraint>\n")
    path = _write(tmp_path, text)
    with pytest.raises(ModelError, match="expected 2 ball constraints"):
        AddMamiPlant(None, model_path=path)


def test_bad_mass_text(tmp_path):
    text = _sdf_text().replace("<mass>30</mass>", "<mass>heavy</mass>", 1)
    path = _write(tmp_path, text)
    with pytest.raises(ModelError, match="plate") as info:
        AddMamiPlant(None, model_path=path)
    assert str(path) in str(info.value)


def test_unassembled_home_pose(tmp_path):
    """Vertex 2 and its constraint moved 1 cm together: well-formed, but leg 2 is open at q = 0."""
    text = _sdf_text()
    old = "-0.5 -0.288675134594813 0"
    assert text.count(old) == 2  # the plate_vertex_2 frame and ball constraint 1's p_BQ
    path = _write(tmp_path, text.replace(old, "-0.51 -0.288675134594813 0"))
    with pytest.raises(ClosureError, match="leg 2") as info:
        MamiModel(model_path=path)
    assert info.value.leg == 2
    assert info.value.residual == pytest.approx(0.01, rel=1e-6)


def test_valid_copy_elsewhere_loads(tmp_path):
    """The same SDF from another folder loads (package://mami_drake resolves)."""
    path = _write(tmp_path, _sdf_text(), "copy.sdf")
    other = MamiModel(model_path=path)
    assert other.mami.model_path == path
    assert other.plant.num_positions() == 10


# -------------------------------------------------------------------- bad parameters
@pytest.mark.parametrize("payload_error", [-1.0, -1.5, float("nan")])
def test_payload_error_making_mass_non_positive(payload_error):
    with pytest.raises(ValueError, match="payload_error"):
        AddMamiPlant(None, ModelParameters(payload_error=payload_error))


@pytest.mark.parametrize("field", ["plate_mass", "large_link_mass", "small_link_mass"])
@pytest.mark.parametrize("value", [0.0, -3.0, float("inf")])
def test_non_positive_masses(field, value):
    with pytest.raises(ValueError, match=field):
        AddMamiPlant(None, ModelParameters(**{field: value}))


@pytest.mark.parametrize("time_step", [0.0, -1e-3, float("nan"), float("inf")])
def test_non_positive_time_step(time_step):
    with pytest.raises(ValueError, match="time_step"):
        AddMamiPlant(None, ModelParameters(time_step=time_step))


def test_tamsi_is_refused():
    with pytest.raises(ValueError, match="discrete_contact_approximation"):
        AddMamiPlant(None, ModelParameters(discrete_contact_approximation="tamsi"))


def test_link_mass_override_scales_inertia():
    heavy = AddMamiPlant(None, ModelParameters(large_link_mass=40.0))
    body = heavy.plant.GetBodyByName("leg1_proximal")
    ctx = heavy.plant.CreateDefaultContext()
    assert body.get_mass(ctx) == 40.0
    # Thin 1 m bar about its centre: m L^2 / 12, scaled with the mass.
    I_Bcm = body.CalcSpatialInertiaInBodyFrame(ctx).Shift(body.CalcCenterOfMassInBodyFrame(ctx))
    assert I_Bcm.CalcRotationalInertia().get_moments()[2] == pytest.approx(40.0 / 12.0, rel=1e-12)


# ------------------------------------------------------------------ installed wheel
@pytest.mark.slow
def test_installed_wheel_finds_its_models(tmp_path):
    """Build a wheel, install it into a fresh venv, load the model from outside the repo."""
    src = tmp_path / "src"
    src.mkdir()
    # Build from a copy so the build does not leave build/ or egg-info in the checkout.
    for name in ("pyproject.toml", "README.md"):
        (src / name).write_bytes((REPO / name).read_bytes())
    for folder in ("mami_drake", "models"):
        subprocess.run(["cp", "-r", str(REPO / folder), str(src / folder)], check=True)
    wheels = tmp_path / "wheels"
    subprocess.run(
        [sys.executable, "-m", "pip", "wheel", str(src), "--no-deps", "-q", "-w", str(wheels)],
        check=True,
        capture_output=True,
    )
    (wheel,) = wheels.glob("mami_drake-*.whl")
    venv = tmp_path / "venv"
    subprocess.run(
        [sys.executable, "-m", "venv", "--system-site-packages", "--without-pip", str(venv)], check=True
    )
    python = venv / "bin" / "python"
    subprocess.run(
        [sys.executable, "-m", "pip", "--python", str(python), "install", "--no-deps", "-q", str(wheel)],
        check=True,
        capture_output=True,
    )
    site = Path(
        subprocess.run(
            [str(python), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
            check=True,
            capture_output=True,
            text=True,
        ).stdout.strip()
    )
    # The dependencies (drake, numpy) live in this test's environment, not in the base
    # interpreter that --system-site-packages exposes: add that environment's
    # site-packages as a plain path. Its .pth files are not processed, so the checkout's
    # editable install stays invisible; the new venv's own site-packages comes first.
    (site / "deps.pth").write_text(sysconfig.get_paths()["purelib"] + "\n")
    outside = tmp_path / "elsewhere"
    outside.mkdir()
    script = (
        "import mami_drake, json\n"
        "from mami_drake import MamiModel, models_dir\n"
        "m = MamiModel()\n"
        "print(json.dumps({'file': mami_drake.__file__, 'models': str(models_dir()),\n"
        "    'nq': m.plant.num_positions(), 'sdf': str(m.mami.model_path),\n"
        "    'res': m.solve_closure([0.05, 0, 0, 0.1, 0, 0]).residual}))\n"
    )
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "VIRTUAL_ENV")}
    out = subprocess.run(
        [str(python), "-c", script], cwd=outside, env=env, check=True, capture_output=True, text=True
    )
    info = json.loads(out.stdout.strip().splitlines()[-1])
    assert Path(info["file"]).resolve().is_relative_to(site.resolve()), info
    assert Path(info["models"]).resolve() == (site / "mami_drake" / "models").resolve(), info
    assert Path(info["sdf"]).resolve().is_relative_to(site.resolve()), info
    assert info["nq"] == 10
    assert info["res"] <= 1e-12
    assert not Path(info["models"]).resolve().is_relative_to(REPO)
    assert mami_drake.__file__.startswith(str(REPO))  # this process still uses the checkout
