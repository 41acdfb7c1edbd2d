"""OctoPrint-Layerscan: install into OctoPrint's virtualenv with `pip install .` (see README.md)."""
import os
import re

from setuptools import setup

HERE = os.path.dirname(os.path.abspath(__file__))

with open(os.path.join(HERE, "README.md")) as readme:
    LONG_DESCRIPTION = readme.read()
with open(os.path.join(HERE, "octoprint_layerscan", "__init__.py")) as package:  # the one place of the version
    VERSION = re.search(r'^__version__ = "([^"]+)"', package.read(), re.M).group(1)

setup(
    name="OctoPrint-Layerscan",
    version=VERSION,
    description="Scans the print between layers with a layerscan daemon (line laser + camera); OctoPrint stays the host",
    long_description=LONG_DESCRIPTION,
    long_description_content_type="text/markdown",
    packages=["octoprint_layerscan"],
    python_requires=">=3.7,<4",
    install_requires=[],  # the standard library only; OctoPrint provides the plugin base classes
    entry_points={"octoprint.plugin": ["layerscan = octoprint_layerscan"]},
    zip_safe=False,
)
