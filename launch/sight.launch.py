"""ROS 2 launch file for the sight node (for users with a ROS 2 installation).

    ros2 launch launch/sight.launch.py params_file:=config/sight_node.yaml image:=/my_camera/image_raw

`sight` is a plain executable (no ROS installation needed to build it); this file starts it with
the params file and a remapping of the image topic, as `ros2 run` would.
"""
from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument, ExecuteProcess
from launch.substitutions import LaunchConfiguration


def generate_launch_description():
    params = LaunchConfiguration("params_file")
    image = LaunchConfiguration("image")
    task = LaunchConfiguration("task")
    sight = LaunchConfiguration("sight")
    return LaunchDescription([
        DeclareLaunchArgument("params_file", default_value="config/sight_node.yaml"),
        DeclareLaunchArgument("image", default_value="/camera/image_raw"),
        DeclareLaunchArgument("task", default_value="/sight/task"),
        DeclareLaunchArgument("sight", default_value="target/release/sight"),
        ExecuteProcess(
            cmd=[sight, "node", "--params-file", params, "--ros-args",
                 "-r", ["/camera/image_raw:=", image],
                 "-r", ["/sight/task:=", task]],
            output="screen",
        ),
    ])
