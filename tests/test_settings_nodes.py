"""A node refuses a bad parameter with one line by the settings rules, naming a misspelt name's likely one."""
import pytest


@pytest.mark.parametrize("args, expected", [
    (("-p", "calibration:=/tmp/camera.yaml"),
     "parameter calibration_file is required ('calibration' was given: did you mean calibration_file?)"),
    (("-p", "calibration_file:=/tmp/camera.yaml", "-p", "peak_threshold:=.nan"),
     "parameter peak_threshold: expected a finite number, got nan"),
    (("-p", "calibration_file:=/tmp/camera.yaml", "-p", "min_depth_samples:=true"),
     "parameter min_depth_samples: expected an integer, got True"),
], ids=["misspelt", "nan", "bool_for_int"])
def test_refused_parameters_give_one_line(nodes, args, expected):
    proc = nodes.start("plen_locate", "refocus_node", ros_args=args)
    assert proc.wait(60) == 2
    log = nodes.log_of(proc)
    assert expected in log, log
    assert "ValueError" not in log and "Traceback" not in log, log
    if "did you mean" in expected:
        assert "unknown parameter 'calibration' ignored (did you mean calibration_file?)" in log, log


def test_an_integer_for_a_float_parameter_is_taken_as_that_float(nodes, tmp_path):
    # as in YAML settings files and --set; rclpy alone would refuse the override's type
    missing = tmp_path / "missing.yaml"
    proc = nodes.start("plen_locate", "refocus_node", ros_args=("-p", f"calibration_file:={missing}",
                                                                "-p", "peak_threshold:=1", "-p", "output_scale:=2"))
    assert proc.wait(60) == 2
    log = nodes.log_of(proc)
    assert "missing.yaml" in log and "peak_threshold" not in log and "output_scale" not in log, log
