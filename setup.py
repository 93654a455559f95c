"""
Packaging hook (metadata and options live in setup.cfg): ships the top-level ``zoo_configs/`` folder inside the
package as ``sb3_mistransfer/zoo_configs/``, so that an installed (non-editable) package finds its rl-zoo configs.
"""

from setuptools import find_packages, setup

setup(
    packages=[
        *find_packages(include=["sb3_mistransfer", "sb3_mistransfer.*", "envs", "envs.*"]),
        "sb3_mistransfer.zoo_configs",
    ],
    package_dir={"sb3_mistransfer.zoo_configs": "zoo_configs"},
    package_data={"sb3_mistransfer": ["py.typed", "version.txt"], "sb3_mistransfer.zoo_configs": ["*.yml"]},
)
