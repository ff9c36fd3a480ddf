"""rodfeed configuration: the schema (`config.schema`) and its loader (`config.loader`).

Error tree::

    ConfigError (ValueError)   a file, key or environment variable that cannot be used
"""

from config.loader import ConfigError, load_config
from config.schema import RodfeedConfig

__all__ = ["ConfigError", "RodfeedConfig", "load_config"]
