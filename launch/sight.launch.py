"""ROS 2 launch file for the sight node (for users with a ROS 2 installation).

    ros2 launch launch/sight.launch.py name:=anticipator namespace:=arm1 \
        params_file:=config/sight_node.yaml use_sim_time:=true \
        remappings:="camera/image_raw:=/arm1/camera/color/image_raw;sight/task:=/planner/task"

`sight` is a plain executable (no ROS installation needed to build it); launch_ros's `Node`
starts it as it starts any node: `sight node --ros-args -r __node:=NAME -r __ns:=/NAMESPACE
--params-file PARAMS_FILE --params-file <use_sim_time> -r FROM:=TO ...`. Topic names are
relative, so the namespace moves them all (`/arm1/camera/image_raw`, `/arm1/sight/trajectories`);
remappings resolve in the namespace too (docs/node.md, Deploying on a robot).
"""
from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument, OpaqueFunction
from launch.substitutions import LaunchConfiguration
from launch_ros.actions import Node


def _node(context):
    get = lambda name: LaunchConfiguration(name).perform(context)  # noqa: E731
    remappings = []
    for rule in get("remappings").replace(",", ";").split(";"):
        rule = rule.strip()
        if not rule:
            continue
        if ":=" not in rule:
            raise RuntimeError(f"remapping '{rule}' is not FROM:=TO")
        src, dst = rule.split(":=", 1)
        remappings.append((src, dst))
    # The older image:= and task:= arguments, still honoured.
    for arg, topic in (("image", "camera/image_raw"), ("task", "sight/task")):
        if get(arg):
            remappings.append((topic, get(arg)))
    parameters = []
    if get("params_file"):
        parameters.append(get("params_file"))
    parameters.append({"use_sim_time": get("use_sim_time").lower() in ("true", "1", "yes")})
    return [
        Node(
            executable=get("sight"),
            arguments=["node"],
            name=get("name"),
            namespace=get("namespace"),
            parameters=parameters,
            remappings=remappings,
            output="screen",
        )
    ]


def generate_launch_description():
    return LaunchDescription([
        DeclareLaunchArgument("name", default_value="sight_node", description="node name (-r __node:=)"),
        DeclareLaunchArgument("namespace", default_value="", description="node namespace (-r __ns:=)"),
        DeclareLaunchArgument("params_file", default_value="config/sight_node.yaml",
                              description="ROS 2 params file ('' for none)"),
        DeclareLaunchArgument("use_sim_time", default_value="false", description="take time from /clock"),
        DeclareLaunchArgument("remappings", default_value="",
                              description="FROM:=TO rules separated by ';' (resolved in the namespace)"),
        DeclareLaunchArgument("image", default_value="", description="remap the image topic to this"),
        DeclareLaunchArgument("task", default_value="", description="remap the task topic to this"),
        DeclareLaunchArgument("sight", default_value="target/release/sight", description="the sight executable"),
        OpaqueFunction(function=_node),
    ])
