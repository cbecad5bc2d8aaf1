"""Packaging beyond what pyproject.toml can say: the repository's top-level ``models/`` folder (the shipped
checkpoints, where users look for them) is installed as the package data ``cw_marl.models``, so an
installed wheel finds them by name (``cw_marl.load_policy("ring4_hetero")``). Everything else is in
pyproject.toml."""

from setuptools import find_packages, setup

setup(
    packages=[*find_packages(include=["cw_marl", "cw_marl.*"]), "cw_marl.models"],
    package_dir={"cw_marl.models": "models"},
    package_data={"cw_marl.models": ["*.pt", "manifest.json", "README.md"]},  # and its __init__.py
)
