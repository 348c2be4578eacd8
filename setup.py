"""The package list of the wheel (everything else is in pyproject.toml).

The folder ``baselines/`` (the reference agents) installs as ``fblin_gym_baselines``: a
top-level ``baselines`` would clash with other packages of that name.  From a checkout,
``python -m baselines.…`` keeps importing the folder under its own name.
"""

from setuptools import find_packages, setup

INSTALLED_NAME = {"baselines": "fblin_gym_baselines"}

packages = find_packages(include=["fblin_gym", "fblin_gym.*"])
for folder, name in INSTALLED_NAME.items():
    packages += [name + p[len(folder):]
                 for p in find_packages(include=[folder, folder + ".*"])]

setup(packages=packages, package_dir=dict(zip(INSTALLED_NAME.values(), INSTALLED_NAME,
                                              strict=True)))
