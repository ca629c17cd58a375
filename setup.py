"""Build of the node's C firmware (firmware_model/firmware/, see docs/firmware.md) and of the
compiled paths of the DBC codec (firmware_model/codec/) and of the bus log (hil/records/).

Everything else is in pyproject.toml. The extensions are optional: where no C compiler (or
no Python headers) is found the install goes on with one line saying so, and the node runs
its Python firmware (``hil run --firmware python``, the default when the C one is missing);
the codec then runs its generated Python (the same frames, slower).
"""
import sys

from setuptools import Extension, setup
from setuptools.command.build_ext import build_ext

# C99 with every warning; not -Werror here, so that another Python's headers warning under
# -pedantic cannot cost a user the C firmware. tests/test_firmware_c.py builds pz_node.c alone
# with -Werror -pedantic -ffreestanding, and with the sanitizers.
STRICT = ["-std=c99", "-Wall", "-Wextra", "-pedantic"]


WITHOUT = {"firmware_model._pzfw": "the node runs its Python firmware (hil run --firmware python)",
           "firmware_model._pzcodec": "the DBC codec runs its generated Python (the same frames, slower)",
           "hil.records._blfenc": "the bus log is written by its Python loop (the same file, slower)"}


class OptionalBuildExt(build_ext):
    def run(self):
        try:
            super().run()
        except Exception as e:   # no compiler at all (DistutilsPlatformError and kin)
            self._skip("the C extensions were", e, "; ".join(WITHOUT.values()))

    def build_extension(self, ext):
        try:
            super().build_extension(ext)
        except Exception as e:   # CompileError, LinkError: a compiler that failed
            self._skip(f"{ext.name} was", e, WITHOUT.get(ext.name, ""))

    @staticmethod
    def _skip(what, e, then):
        print(f"piezo-hil: {what} not built ({type(e).__name__}: {str(e).strip()[:200]}); {then}", file=sys.stderr)


setup(
    ext_modules=[Extension("firmware_model._pzfw",
                           sources=["firmware_model/firmware/pz_node.c", "firmware_model/firmware/_pzfw.c"],
                           include_dirs=["firmware_model/firmware", "firmware_model/codec"],
                           depends=["firmware_model/firmware/pz_node.h", "firmware_model/firmware/pz_hal.h",
                                    "firmware_model/codec/pz_message.h"],
                           extra_compile_args=STRICT, optional=True),
                 # the DBC codec's compiled path (firmware_model.protocol.FastCodec; Python without it)
                 Extension("firmware_model._pzcodec", sources=["firmware_model/codec/_pzcodec.c"],
                           extra_compile_args=STRICT, optional=True),
                 # the bus log's compiled path (hil.records.blf; Python without it)
                 Extension("hil.records._blfenc", sources=["hil/records/_blfenc.c"],
                           include_dirs=["firmware_model/codec"], depends=["firmware_model/codec/pz_message.h"],
                           extra_compile_args=STRICT, optional=True)],
    cmdclass={"build_ext": OptionalBuildExt},
)
