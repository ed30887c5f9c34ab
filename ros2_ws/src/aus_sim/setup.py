from setuptools import find_packages, setup

package_name = "aus_sim"

setup(
    name=package_name,
    version="0.1.0",
    packages=find_packages(exclude=["test"]),
    data_files=[
        ("share/ament_index/resource_index/packages", ["resource/" + package_name]),
        ("share/" + package_name, ["package.xml"]),
    ],
    python_requires=">=3.11",
    # aus_msgs_py is a sibling package of this workspace; rclpy comes from ROS 2 or the ros-jazzy-* wheels.
    install_requires=["numpy", "scipy", "networkx", "gymnasium"],
    # Optional, for the env with standard libraries (examples/, README "Using the core from Python"):
    # Stable-Baselines3 with sb3-contrib's MaskablePPO, and torch-geometric for aus_sim.graph_data.
    # torch stays pinned to the project's CPU build.
    extras_require={"examples": ["torch==2.13.0", "stable-baselines3", "sb3-contrib", "torch-geometric"]},
    zip_safe=True,
    description="Swarm model and simulator for online resilient recovery (MPGPD-RC)",
    license="Apache-2.0",
    entry_points={
        "console_scripts": [
            "aus-topology = aus_sim.cli:topology_main",
            "aus-sim = aus_sim.sim_node:main",
        ],
    },
)
