"""Hand parameter files: presets load, user files are validated with clear errors."""

import pytest

from handplan.dynamics.hand_params import load_hand, save_hand
from handplan.errors import InputError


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
