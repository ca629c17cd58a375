"""piezo-hil bench: runs, records, campaigns and identification over CAN."""
__version__ = "0.1.0"
