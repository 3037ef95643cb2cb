"""Shipped scenario files (TOML) and case data (CSV): installed as ``gridswarm.scenarios``."""
