"""The one packaging fact pyproject.toml cannot state: ``weights/`` ships inside the wheel.

setuptools maps a package to another folder only through ``package_dir`` beside an explicit package list, so
the shipped teacher becomes package data of the import package ``fr3d_weights`` (folder ``weights/``); a plain
``pip install .`` then carries it and ``pipeline.infra.paths.default_teacher_weights`` finds it there. Everything
else (metadata, dependencies, package data patterns) is in pyproject.toml.
"""

from setuptools import find_namespace_packages, setup

setup(
    packages=[*find_namespace_packages(include=["fr3d_core*", "pipeline*", "flows*", "cache_schema*"]), "fr3d_weights"],
    package_dir={"fr3d_weights": "weights"},
)
