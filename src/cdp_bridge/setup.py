from setuptools import setup

package_name = "cdp_bridge"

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
    description="The CDP stack's ROS bridge: message conversions, QoS, parameter declaration.",
    license="MIT",
)
