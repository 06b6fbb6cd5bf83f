from setuptools import setup

package_name = "cdp_policy_node"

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
    description="Policy node: an exported CDP policy (ONNX) served on a robot, per message "
                "and per goal, with hold actions for bad input and a watchdog.",
    license="MIT",
    entry_points={"console_scripts": [
        "policy_node = cdp_policy_node.policy_node:main",
    ]},
)
