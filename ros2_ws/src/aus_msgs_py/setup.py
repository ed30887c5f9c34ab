from setuptools import find_packages, setup

package_name = "aus_msgs_py"

setup(
    name=package_name,
    version="0.1.0",
    packages=find_packages(exclude=["test"]),
    data_files=[
        ("share/ament_index/resource_index/packages", ["resource/" + package_name]),
        ("share/" + package_name, ["package.xml"]),
    ],
    python_requires=">=3.11",
    # rclpy and the message packages come from a sourced ROS 2 Jazzy or the
    # ros-jazzy-* wheels listed in the workspace's requirements.txt.
    install_requires=["numpy", "rosbags", "mcap"],
    zip_safe=True,
    description="AUS message contract: topic names, QoS profiles, codecs to standard ROS 2 types",
    license="Apache-2.0",
    entry_points={
        "console_scripts": [
            "aus-record = aus_msgs_py.recorder:main",
            "aus-replay = aus_msgs_py.replay:main",
        ],
    },
)
