"""The virtual amplifier/sensor node: firmware (Python, node.py, or C, firmware/), physics,
chamber, the node process and its simulation channel."""


def c_firmware_missing() -> str | None:
    """None when the C firmware (the extension firmware_model._pzfw, a small module that
    needs nothing else) imports, else why not: for checking settings without loading the
    node."""
    try:
        from . import _pzfw  # noqa: F401
    except ImportError:
        return "the C firmware is not built (no C compiler at install?); reinstall with one (pip install -e .)"
    return None
