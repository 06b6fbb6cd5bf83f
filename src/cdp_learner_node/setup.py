from setuptools import setup

package_name = "cdp_learner_node"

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
    description="Learner node: DDPG+HER training, policy publishing, epoch reports and checkpoints.",
    license="MIT",
    entry_points={"console_scripts": [
        "learner_node = cdp_learner_node.learner_node:main",
        "evaluate = cdp_learner_node.evaluate:main",
        "export = cdp_learner_node.export:main",
    ]},
)
