"""Build hook: the wheel carries the repository's models/ and config/ as tracker/_data/ (core.config.data_path).

Everything else is in pyproject.toml. An editable install reads models/ and config/ where they are.
"""
import shutil
from pathlib import Path

from setuptools import setup
from setuptools.command.build_py import build_py

DATA_DIRS = ("models", "config")


class BuildWithData(build_py):
    def run(self):
        super().run()
        if getattr(self, "editable_mode", False):
            return
        for name in DATA_DIRS:
            dest = Path(self.build_lib) / "tracker" / "_data" / name
            shutil.rmtree(dest, ignore_errors=True)
            shutil.copytree(name, dest)


setup(cmdclass={"build_py": BuildWithData})
