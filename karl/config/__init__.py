"""Versioned configuration data (TOML) and its validated schema."""

from karl.config.schema import CONFIG_DIR, builtin_path, check_version, from_dict, load_file, read_toml

__all__ = ["CONFIG_DIR", "builtin_path", "check_version", "from_dict", "load_file", "read_toml"]
