"""Build hook: compile the simulator's kernels ahead of time (``quadcrawler._aot``).

Everything else about the package is in ``pyproject.toml``. The extension is
built by numba's ``pycc`` from the JIT kernels' own source
(``src/quadcrawler/_aot_build.py``); if that build fails (no C compiler, say),
the install goes on without it and the package uses numba's JIT, as
``quadcrawler._compiled`` explains.
"""

import sys
from pathlib import Path

from setuptools import setup

sys.path.insert(0, str(Path(__file__).resolve().parent / "src"))


def _extensions():
    try:
        from quadcrawler._aot_build import extension

        return [extension()]
    except Exception as exc:
        print(f"quadcrawler: the install-time kernels will not be built ({exc})",
              file=sys.stderr)
        return []


EXTENSIONS = _extensions()  # first: numba's pycc then patches setuptools' build_ext

from setuptools.command.build_ext import build_ext  # noqa: E402 (after the patch)


class optional_build_ext(build_ext):
    """Build the kernels' extension if it can be built; warn and go on if not."""

    def run(self):
        try:
            super().run()
        except Exception as exc:
            self.warn(f"quadcrawler: the install-time kernels were not built ({exc}); "
                      "numba's JIT will compile them on first use")

    def build_extension(self, ext):
        try:
            super().build_extension(ext)
        except Exception as exc:
            self.warn(f"quadcrawler: the install-time kernels were not built ({exc}); "
                      "numba's JIT will compile them on first use")


setup(ext_modules=EXTENSIONS, cmdclass={"build_ext": optional_build_ext})
