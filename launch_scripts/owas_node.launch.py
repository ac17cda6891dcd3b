"""ROS 2 launch file for the owas node (for a machine with ROS 2 installed).

    ros2 launch launch_scripts/owas_node.launch.py config:=config/bimacs.yaml \
        [model:=path/to/model.safetensors] [name:=owas] [namespace:=/] [remap:="a:=b c:=d"] \
        [params_file:=params.yaml] [owas_bin:=owas]

The owas binary is a ros2-client (RustDDS) node, not an rclcpp/rclpy one, so it is started
with ExecuteProcess; its settings come from the runtime config, which the arguments here
override. `params_file` is a ROS 2 parameters file (the format `ros2 param dump /owas` writes;
parameter names are the config's dotted keys, e.g. `novelty.threshold`), applied last, as
`--ros-args --params-file`. While the node runs, `ros2 param get/set/describe/dump` reach it. ROS_DOMAIN_ID is passed through from the environment. SIGINT from
`ros2 launch` (Ctrl-C) shuts the node down cleanly.
"""

from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument, ExecuteProcess, OpaqueFunction
from launch.substitutions import LaunchConfiguration


def _node(context, *args, **kwargs):
    get = lambda k: LaunchConfiguration(k).perform(context)
    cmd = [get("owas_bin"), "node", "--config", get("config")]
    if get("model"):
        cmd += ["--model", get("model")]
    if get("name"):
        cmd += ["--name", get("name")]
    if get("namespace"):
        cmd += ["--namespace", get("namespace")]
    for rule in get("remap").split():
        cmd += ["--remap", rule]
    if get("params_file"):
        cmd += ["--ros-args", "--params-file", get("params_file")]
    return [
        ExecuteProcess(
            cmd=cmd,
            name=get("name") or "owas",
            output="screen",
            additional_env={"ROS_DISTRO": "jazzy"},
            sigterm_timeout="10",
        )
    ]


def generate_launch_description():
    return LaunchDescription(
        [
            DeclareLaunchArgument("config", default_value="config/bimacs.yaml",
                                  description="owas runtime config (YAML)"),
            DeclareLaunchArgument("model", default_value="",
                                  description="model file (overrides the config)"),
            DeclareLaunchArgument("name", default_value="", description="node name"),
            DeclareLaunchArgument("namespace", default_value="", description="node namespace"),
            DeclareLaunchArgument("remap", default_value="",
                                  description="space-separated from:=to topic remaps"),
            DeclareLaunchArgument("params_file", default_value="",
                                  description="ROS 2 parameters file (ros2 param dump format)"),
            DeclareLaunchArgument("owas_bin", default_value="owas",
                                  description="path of the owas binary"),
            OpaqueFunction(function=_node),
        ]
    )
