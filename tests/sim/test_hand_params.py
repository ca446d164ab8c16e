"""Hand parameter files: presets load, user files are validated with clear errors."""

from importlib import resources

import numpy as np
import pytest
import yaml

from handplan.sim.hand_params import hand_from_dict, load_hand, save_hand
from handplan.errors import InputError

from scenario_fixtures import number_paths, with_value  # noqa: E402  (tests/ is on sys.path)


def test_presets_load_and_round_trip(tmp_path):
    blue = load_hand("blue")
    assert blue.name == "blue" and blue.actuator_limits == (0.02, 0.9) and blue.max_load == 280
    path = tmp_path / "copy.yaml"
    save_hand(blue, path)
    assert load_hand(path) == blue


@pytest.mark.parametrize(
    "text, field",
    [
        ("grasp_load: [1, 2]\n", "grasp_load"),
        ("stiffnes: 3\n", "stiffnes"),
        ("finger: {stiffness: [1]}\n", "finger.stiffness"),
        ("fingers: [{}]\n", "fingers"),
        ("actuator_limits: [0.5, 0.1]\n", "actuator_limits"),
        ("finger: {joint_limits: [[1, 0], [0, 1]]}\n", "finger.joint_limits"),
        ("grasp_load: 300\n", "grasp_load"),
        ("substeps: 0\n", "substeps"),
    ],
)
def test_malformed_hand_files_name_the_field(tmp_path, text, field):
    path = tmp_path / "hand.yaml"
    path.write_text(text)
    with pytest.raises(InputError) as err:
        load_hand(path)
    assert str(path) in str(err.value) and field in str(err.value)


def test_bad_yaml_and_unknown_preset(tmp_path):
    path = tmp_path / "bad.yaml"
    path.write_text("a: [1, 2\n")
    with pytest.raises(InputError, match="not valid YAML"):
        load_hand(path)
    with pytest.raises(InputError, match="unknown hand 'green'"):
        load_hand("green")
    with pytest.raises(InputError, match="not found"):
        load_hand(tmp_path / "missing.yaml")


def test_partial_file_overrides_blue(tmp_path):
    path = tmp_path / "soft.yaml"
    path.write_text("name: soft\nfinger:\n  stiffness: [5000, 10000]\n")
    hand = load_hand(path)
    assert hand.name == "soft"
    assert all(f.stiffness == (5000.0, 10000.0) for f in hand.fingers)
    assert hand.unit_angle == load_hand("blue").unit_angle


@pytest.mark.parametrize(
    "text, field",
    [
        ("max_load: .inf\n", "max_load"),
        ("grasp_load: .nan\n", "grasp_load"),
        ("finger: {tendon_gain: .inf}\n", "finger.tendon_gain"),
        ("finger: {stiffness: [.nan, 15000]}\n", "finger.stiffness[0]"),
        ("finger: {damping: [1000, .nan]}\n", "finger.damping[1]"),
        ("finger: {link_mass: [1.0e-12, 0.01]}\n", "finger.link_mass[0]"),
        ("substeps: 1000000000\n", "substeps"),
        ("solver_iterations: 1000000000\n", "solver_iterations"),
        ("object_friction: -1\n", "object_friction"),
        ("finger: {pad_friction: -0.5}\n", "finger.pad_friction"),
        ("gravity: [0, .inf]\n", "gravity[1]"),
        ("palm_center: [1.0e300, 0]\n", "palm_center[0]"),
        ("fingers: [{}, {rest_angles: [0, 100]}]\n", "fingers[1].rest_angles[1]"),
        ("finger: {joint_limits: [[-1, 1], [0, .inf]]}\n", "finger.joint_limits[1][1]"),
        ("drop_no_contact_steps: 2.5\n", "drop_no_contact_steps"),
        ("1: 2\nname: x\n", "1"),
    ],
)
def test_out_of_range_values_name_the_field_and_the_range(tmp_path, text, field):
    path = tmp_path / "hand.yaml"
    path.write_text(text)
    with pytest.raises(InputError) as err:
        load_hand(path)
    assert err.value.field == field and str(path) in str(err.value)
    if field != "1":
        assert "expected" in err.value.problem and "[" in err.value.problem


def test_unreadable_hand_file_is_an_input_error(tmp_path):
    path = tmp_path / "binary.yaml"
    path.write_bytes(b"\xff\xfe\x00name")
    with pytest.raises(InputError, match="not UTF-8 text|cannot read"):
        load_hand(path)


@pytest.mark.parametrize("preset", ["blue", "red"])
def test_every_hand_calibrate_can_write_stays_valid(tmp_path, preset):
    """The calibration's parameters at their bounds, together, give hands the loader accepts."""
    from handplan.calibration.parameters import PARAMETERS, ParameterSpace

    space = ParameterSpace(load_hand(preset), tuple(PARAMETERS.values()))
    rng = np.random.default_rng(0)
    corners = [np.zeros(space.dim), np.ones(space.dim)] + [rng.integers(0, 2, space.dim).astype(float)
                                                           for _ in range(20)]
    for k, t in enumerate(corners):
        path = tmp_path / f"cal{k}.yaml"
        save_hand(space.hand(t, name=f"cal{k}"), path)
        assert load_hand(path).name == f"cal{k}"


@pytest.mark.parametrize("preset", ["blue", "red"])
def test_absurd_numbers_in_every_field_of_a_preset_are_one_line_errors(preset):
    """A clumsy user's hand file: inf, nan, huge, wrong types in each number in turn."""

    base = yaml.safe_load(resources.files("handplan").joinpath("presets", f"{preset}.yaml").read_text())
    paths = list(number_paths(base))
    assert len(paths) > 50
    for path in paths:
        for bad in (float("inf"), float("nan"), 1e300, -1e300, 10**20, "1e9", None, True, [1.0]):
            with pytest.raises(InputError) as err:
                hand_from_dict(with_value(base, path, bad), "hand.yaml")
            assert err.value.field and "\n" not in str(err.value), (path, bad)


def test_a_saved_hand_replaces_a_symlink_never_writing_through_it(tmp_path):
    target = tmp_path / "shared_hand.yaml"
    target.write_text("keep me")
    link = tmp_path / "my_hand.yaml"
    link.symlink_to(target)
    save_hand(load_hand("red"), link)
    assert target.read_text() == "keep me" and not link.is_symlink()
    assert load_hand(str(link)).name == load_hand("red").name
