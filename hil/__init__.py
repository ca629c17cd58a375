"""piezo-hil bench: runs, records, campaigns and identification over CAN."""
__version__ = "0.1.0"


def versions() -> dict:
    """This bench's version and the protocol's (the DBC's VERSION line), read without
    loading cantools: ``{"hil": "0.1.0", "dbc": "piezo-hil 2"}``."""
    from importlib import resources
    dbc = "unknown"
    try:
        with (resources.files("firmware_model") / "dbc" / "piezo_hil.dbc").open(encoding="utf-8") as f:
            for line in f:
                if line.startswith("VERSION"):
                    dbc = line.split('"')[1]
                    break
    except (OSError, IndexError):
        pass
    return {"hil": __version__, "dbc": dbc}
