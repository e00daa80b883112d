"""Static browser assets (viewer extras, the WebXR client page), shipped as package data. None yet."""

from pathlib import Path

ASSET_DIR = Path(__file__).parent
