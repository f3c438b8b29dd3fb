# Everything (metadata, dependencies, extras, console scripts) is in pyproject.toml; this file only
# lets tools that still call ``setup.py`` directly build the package.
from setuptools import setup

setup()
