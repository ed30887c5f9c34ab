from setuptools import find_packages, setup

package_name = "aus_policy"

setup(
    name=package_name,
    version="0.1.0",
    packages=find_packages(exclude=["test"]),
    data_files=[
        ("share/ament_index/resource_index/packages", ["resource/" + package_name]),
        ("share/" + package_name, ["package.xml"]),
    ],
    python_requires=">=3.11",
    # aus_sim is a sibling package of this workspace (installed by `make setup` or colcon).
    install_requires=["numpy", "matplotlib", "tqdm", "safetensors", "torch==2.13.0"],  # torch pinned: the CPU build
    # Optional, never part of the default install: the live view in Foxglove (aus-view, aus-run --foxglove;
    # make setup-foxglove) and `aus-eval --backend ray` (make setup-ray).
    extras_require={"foxglove": ["foxglove-sdk>=0.30,<0.31"], "ray": ["ray==2.61.0"]},
    zip_safe=True,
    description="Recovery policies for autonomous unmanned swarms and the evaluation command",
    license="Apache-2.0",
    entry_points={
        "console_scripts": [
            "aus-eval = aus_policy.evaluate:main",
            "aus-policy = aus_policy.policy_node:main",
            "aus-run = aus_policy.runner:main",
            "aus-view = aus_policy.view_node:main",
        ],
    },
)
