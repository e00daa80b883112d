"""Typed configuration files and the flags that override them, generated from the configuration dataclasses
(`tree`: dataclass <-> dict, `toml_file`: read / write TOML, `flags`: argparse options naming fields)."""

from teleserver.settings.flags import Flag, flag
from teleserver.settings.flags import add as add_flags
from teleserver.settings.flags import apply as apply_flags
from teleserver.settings.toml_file import dump_config, dumps
from teleserver.settings.toml_file import load as load_config
from teleserver.settings.tree import SettingsError, from_dict, to_dict

__all__ = ["Flag", "SettingsError", "add_flags", "apply_flags", "dump_config", "dumps", "flag", "from_dict",
           "load_config", "to_dict"]
