"""The virtual amplifier/sensor node: firmware (Python, node.py, or C, firmware/), physics,
chamber, the node process and its simulation channel."""


def c_firmware_missing() -> str | None:
    """None when the C firmware (the extension firmware_model._pzfw) is built, else why not:
    a light check (no import of the node) for checking settings."""
    from importlib.util import find_spec
    if find_spec("firmware_model._pzfw") is None:
        return "the C firmware is not built (no C compiler at install?); reinstall with one (pip install -e .)"
    return None
