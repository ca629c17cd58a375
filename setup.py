"""Build of the node's C firmware (firmware_model/firmware/, see docs/firmware.md).

Everything else is in pyproject.toml. The extension is optional: where no C compiler (or
no Python headers) is found the install goes on with one line saying so, and the node runs
its Python firmware (``hil run --firmware python``, the default when the C one is missing).
"""
import sys

from setuptools import Extension, setup
from setuptools.command.build_ext import build_ext

# C99 with every warning; not -Werror here, so that another Python's headers warning under
# -pedantic cannot cost a user the C firmware. tests/test_firmware_c.py builds pz_node.c alone
# with -Werror -pedantic -ffreestanding, and with the sanitizers.
STRICT = ["-std=c99", "-Wall", "-Wextra", "-pedantic"]


class OptionalBuildExt(build_ext):
    def run(self):
        try:
            super().run()
        except Exception as e:   # no compiler at all (DistutilsPlatformError and kin)
            self._skip(e)

    def build_extension(self, ext):
        try:
            super().build_extension(ext)
        except Exception as e:   # CompileError, LinkError: a compiler that failed
            self._skip(e)

    @staticmethod
    def _skip(e):
        print(f"piezo-hil: the C firmware was not built ({type(e).__name__}: {str(e).strip()[:200]}); "
              "the node runs its Python firmware (hil run --firmware python)", file=sys.stderr)


setup(
    ext_modules=[Extension("firmware_model._pzfw",
                           sources=["firmware_model/firmware/pz_node.c", "firmware_model/firmware/_pzfw.c"],
                           include_dirs=["firmware_model/firmware"],
                           depends=["firmware_model/firmware/pz_node.h", "firmware_model/firmware/pz_hal.h"],
                           extra_compile_args=STRICT, optional=True)],
    cmdclass={"build_ext": OptionalBuildExt},
)
