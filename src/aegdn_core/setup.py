from setuptools import find_packages, setup

PACKAGE = "aegdn_core"

setup(
    name=PACKAGE,
    version="0.1.0",
    packages=find_packages(exclude=["test"]),
    package_data={PACKAGE: ["weights/*.safetensors", "weights/*.json", "weights/*.md"]},
    data_files=[
        ("share/ament_index/resource_index/packages", [f"resource/{PACKAGE}"]),
        (f"share/{PACKAGE}", ["package.xml"]),
    ],
    install_requires=["setuptools"],
    zip_safe=True,
    maintainer="AE-GDN ROS maintainers",
    maintainer_email="maintainers@aegdn-ros.invalid",
    description="AE-GDN grasp detection without ROS.",
    license="Apache-2.0",
    extras_require={"test": ["pytest"]},
    entry_points={"console_scripts": ["aegdn = aegdn_core.cli:main"]},
)
