from setuptools import setup

package_name = "cdp_env_node"

setup(
    name=package_name,
    version="0.1.0",
    packages=[package_name],
    data_files=[
        ("share/ament_index/resource_index/packages", ["resource/" + package_name]),
        ("share/" + package_name, ["package.xml"]),
    ],
    install_requires=["setuptools"],
    zip_safe=True,
    maintainer="CDP team",
    maintainer_email="cdp-team@example.com",
    description="MuJoCo simulation node: runs N environments with the newest policy and publishes finished episodes.",
    license="MIT",
    entry_points={"console_scripts": ["env_node = cdp_env_node.env_node:main",
                                    "sim_robot = cdp_env_node.sim_robot:main"]},
)
