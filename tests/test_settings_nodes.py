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


def test_live_changes_pass_the_same_rules(nodes, rclpy_context):
    import math

    import rclpy
    from rcl_interfaces.msg import Parameter, ParameterType, ParameterValue
    from rcl_interfaces.srv import DescribeParameters, SetParameters
    from rclpy.executors import SingleThreadedExecutor

    from conftest import spin_until

    proc = nodes.start("plen_track", "tracker_node")
    node = rclpy.create_node("setter", context=rclpy_context)
    executor = SingleThreadedExecutor(context=rclpy_context)
    executor.add_node(node)
    setter = node.create_client(SetParameters, "/tracker_node/set_parameters")
    describer = node.create_client(DescribeParameters, "/tracker_node/describe_parameters")
    assert spin_until(node, lambda: setter.service_is_ready() and describer.service_is_ready(), 30.0, executor), \
        nodes.log_of(proc)

    def call(client, request):
        future = client.call_async(request)
        assert spin_until(node, future.done, 10.0, executor)
        return future.result()

    def set_double(name, value):
        request = SetParameters.Request(parameters=[Parameter(name=name, value=ParameterValue(
            type=ParameterType.PARAMETER_DOUBLE, double_value=value))])
        return call(setter, request).results[0]

    refused = set_double("z_weight", math.nan)
    assert not refused.successful
    assert set_double("z_weight", 0.1).successful
    integer = SetParameters.Request(parameters=[Parameter(name="min_frames_for_prediction", value=ParameterValue(
        type=ParameterType.PARAMETER_INTEGER, integer_value=2))])
    combination = call(setter, integer).results[0]  # fit_order 2 needs 3 points
    assert not combination.successful and "min_frames_for_prediction" in combination.reason
    described = call(describer, DescribeParameters.Request(names=["search_radius_mm"])).descriptors[0]
    assert (described.floating_point_range[0].from_value, described.floating_point_range[0].to_value) == (1e-6, 1e4)
    assert "Unit: mm." in described.description
    node.destroy_node()
