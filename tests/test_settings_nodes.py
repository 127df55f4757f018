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
