"""Ship the repository's top-level `profiles/*.toml` (the hardware profiles) as package data.

The profiles stay where the design puts them, `profiles/` at the top of the repository, and a
built wheel carries a copy as `toolchain/profiles/*.toml`, read with importlib.resources
(`toolchain.latency.profiles.shipped_profile_dir`). An editable install (`pip install -e .`, what
`make setup` does) copies nothing: there the loader reads the checkout's `profiles/` directly.
`host.toml` (a measured calibration of one machine, written by older versions into `profiles/`)
is never shipped. All other metadata lives in pyproject.toml.
"""

import shutil
from pathlib import Path

from setuptools import setup
from setuptools.command.build_py import build_py

HERE = Path(__file__).resolve().parent


class build_py_with_profiles(build_py):
    def run(self):
        super().run()
        if getattr(self, "editable_mode", False):
            return
        dest = Path(self.build_lib) / "toolchain" / "profiles"
        shutil.rmtree(dest, ignore_errors=True)          # no stale profile from an earlier build
        dest.mkdir(parents=True)
        for f in sorted((HERE / "profiles").glob("*.toml")):
            if f.name != "host.toml":
                shutil.copyfile(f, dest / f.name)


setup(cmdclass={"build_py": build_py_with_profiles})
