"""``foldloop rig check`` on the example lab rig (the simulator behind a camera and arms, its
ground truth hidden) and on that rig broken one way each: a clear report and exit 0 when good,
exit 1 with the first problem in one line otherwise, never a traceback. Also the calibration
file's validation and the rig factory's ways of being named."""

from __future__ import annotations

import json

import numpy as np
import pytest
from click.testing import CliRunner
from mocks.lab_rigs import calibration_file

from foldloop.cli import main
from robot_worker.calibration import load_calibration
from robot_worker.rig_check import CheckFailed, check_frame
from robot_worker.rig_factory import RigSettings, build_rig
from store.errors import InvalidInput


def _check(*args: str):
    return CliRunner().invoke(main, ["rig", "check", *args])


def _one_line_error(result) -> str:
    assert result.exit_code == 1, result.output
    assert "Traceback" not in result.output
    last = result.output.strip().splitlines()[-1]
    assert last.startswith("Error: ")
    return last


@pytest.mark.slow
def test_the_example_rig_passes_with_its_ground_truth_hidden_and_moves(tmp_path):
    calibration = calibration_file(tmp_path)
    result = _check("mocks.lab_rigs:coarse", "--calibration", str(calibration), "--move")
    assert result.exit_code == 0, result.output
    lines = result.output.splitlines()
    assert lines[-1] == "rig mocks.lab_rigs:coarse passed every check (the arms moved)"
    assert "ok    connected" in lines and "ok    closed" in lines
    frames = [line for line in lines if line.startswith("ok    frame ")]
    assert len(frames) == 2 and all("ground truth: none, as a lab's rig" in line for line in frames)
    assert any(line.startswith("ok    fling(") and " ran; frame after it: " in line for line in lines)
    assert any(line.startswith("ok    pick_and_place(") for line in lines)
    assert "ok    metrics: none (a lab's rig; an episode succeeds when both folds ran)" in lines


@pytest.mark.parametrize(("spec", "message"), [
    ("mocks.lab_rigs:points_2d", "points_xyz is ("),
    ("mocks.lab_rigs:unplugged_camera", "observe() raised RuntimeError: camera not found on USB 2-1"),
    ("mocks.lab_rigs:no_drag", "returned a _NoDrag, which lacks drag"),
    ("mocks.lab_rigs:camera_above_calibration", "the table in the depth lies -5.0 cm from the calibration's table"),
    ("mocks.lab_rigs:make_robot", "mocks.lab_rigs has no 'make_robot'"),
    ("mocks.lab_rig:coarse", "no module named 'mocks.lab_rig'"),
    ("tests/mocks/nowhere.py:coarse", "no rig file tests/mocks/nowhere.py"),
    ("ur5-pair", "no rig named 'ur5-pair' in the foldloop.rigs entry points"),
])
def test_a_broken_rig_is_refused_in_one_line(tmp_path, spec, message):
    last = _one_line_error(_check(spec, "--calibration", str(calibration_file(tmp_path))))
    assert message in last, last


def test_points_of_two_coordinates_are_named_with_their_shape(tmp_path):
    last = _one_line_error(_check("mocks.lab_rigs:points_2d", "--calibration", str(calibration_file(tmp_path))))
    assert "points_xyz is (" in last and ", 2) float32; it must be (N, 3) float32 world-frame metres" in last


def test_a_frame_off_the_calibration_file_is_refused(tmp_path):
    """The rig's frames come from one camera, the calibration file describes another."""
    (tmp_path / "small").mkdir(), (tmp_path / "large").mkdir()
    rig = build_rig("mocks.lab_rigs:coarse", RigSettings("t", load_calibration(calibration_file(tmp_path / "small"))))
    other = load_calibration(calibration_file(tmp_path / "large", scale=0.5))
    with pytest.raises(CheckFailed, match="the frame is 160 x 120; the calibration calibration.yaml is for 320 x 240"):
        check_frame(rig.observe(), other, min_points=100)


def _without_height(data):
    del data["camera"]["height"]


@pytest.mark.parametrize(("change", "message"), [
    (_without_height, "camera.height: Field required"),
    (lambda data: data["table"].update(offset=0.2), "the table lies +0.200 m from z = 0"),
    (lambda data: data["table"].update(normal=[0.0, 0.5, 1.0]), "the table's normal is 26.6 deg from world +z"),
    (lambda data: data.update(workspace={"min": [1, 1, 1], "max": [0, 0, 0]}),
     "the workspace's min [1.0, 1.0, 1.0] must be below its max"),
    (lambda data: data["camera"].update(intrinsics=[[525.0, 0.0, 900.0], [0.0, 525.0, 60.0], [0.0, 0.0, 1.0]]),
     "the principal point (900.0, 60.0) lies outside the 160 x 120 image"),
    (lambda data: data["camera"].update(extrinsics=np.eye(4).tolist()), "the camera sits 0.00 m above the table"),
    (lambda data: data["camera"].update(extrinsics=[[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 1.8], [0, 0, 0, 1]]),
     "the camera does not look down at the table"),
    (lambda data: data.update(lens="wide"), "lens: Extra inputs are not permitted"),
])
def test_a_bad_calibration_file_is_refused_in_one_line(tmp_path, change, message):
    data = json.loads(calibration_file(tmp_path, suffix=".json").read_text())
    change(data)
    path = tmp_path / "bad.json"
    path.write_text(json.dumps(data))
    with pytest.raises(InvalidInput) as refused:
        load_calibration(path)
    assert str(refused.value).startswith(f"{path}: ") and message in str(refused.value), refused.value
    assert "\n" not in str(refused.value)
    last = _one_line_error(_check("mocks.lab_rigs:coarse", "--calibration", str(path)))
    assert message in last


def test_yaml_and_json_calibrations_are_the_same_and_unparseable_files_say_so(tmp_path):
    as_yaml = load_calibration(calibration_file(tmp_path))
    as_json = load_calibration(calibration_file(tmp_path, suffix=".json"))
    assert as_yaml.model_dump() == as_json.model_dump() and as_yaml.sha256 != as_json.sha256
    assert as_yaml.sample_fields() == {"table_plane": [0.0, 0.0, 1.0, 0.0],
                                       "calibration": {"file": "calibration.yaml", "sha256": as_yaml.sha256}}
    broken = tmp_path / "broken.yaml"
    broken.write_text("camera: [unclosed")
    with pytest.raises(InvalidInput, match="broken.yaml does not parse"):
        load_calibration(broken)
    with pytest.raises(InvalidInput, match="a calibration is a .yaml, .yml or .json file, not lab.toml"):
        (tmp_path / "lab.toml").write_text("")
        load_calibration(tmp_path / "lab.toml")


def test_an_installed_lab_package_is_found_by_its_entry_point_name(tmp_path, monkeypatch):
    """A distribution on the path whose entry_points.txt declares a rig in foldloop.rigs."""
    info = tmp_path / "mylab-0.1.dist-info"
    info.mkdir()
    (info / "METADATA").write_text("Metadata-Version: 2.1\nName: mylab\nVersion: 0.1\n")
    (info / "entry_points.txt").write_text("[foldloop.rigs]\nbench-pair = mocks.lab_rigs:coarse\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    rig = build_rig("bench-pair", RigSettings("t", load_calibration(calibration_file(tmp_path))))
    assert type(rig).__name__ == "CountingLabRig"
    last = _one_line_error(_check("bench-pair-2"))
    assert "(installed: bench-pair)" in last


def test_a_factory_without_arguments_is_called_bare(tmp_path, monkeypatch):
    module = tmp_path / "bare_rig.py"
    module.write_text("from mocks.mock_rig import MockRig\n\ndef make():\n    return MockRig()\n")
    rig = build_rig(f"{module}:make", RigSettings("t"))
    assert type(rig).__name__ == "MockRig"
