from setuptools import setup

package_name = "cdp_tools"

setup(
    name=package_name,
    version="0.1.0",
    packages=[package_name, f"{package_name}.ros2cli"],
    data_files=[
        ("share/ament_index/resource_index/packages", ["resource/" + package_name]),
        ("share/" + package_name, ["package.xml"]),
    ],
    install_requires=["setuptools"],
    zip_safe=True,
    maintainer="CDP team",
    maintainer_email="cdp-team@example.com",
    description="Command-line tools of the CDP stack (a ros2cli-like `ros2` command).",
    license="MIT",
    entry_points={"console_scripts": ["plot = cdp_tools.plot:main"]},
)
