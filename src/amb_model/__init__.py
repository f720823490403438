"""amb_model: the shared, pure-numerical description of an electromagnetic rotary table.

Config loading and validation (:mod:`amb_model.config`), parameter schema
(:mod:`amb_model.schema`), geometry (:mod:`amb_model.geometry`), force law (4)-(8) and its
linearisation (:mod:`amb_model.force_law`), mass matrix (32) (:mod:`amb_model.mass`) and the
derived :class:`TableModel`.  No rclpy.
"""

from .config import ConfigError, TableConfig, load_parameters
from .holding import holding_currents, holding_force_q
from .model import TableModel, load_table
from .schema import TABLE_PARAMETERS, ParamSpec

__all__ = ["TABLE_PARAMETERS", "ConfigError", "ParamSpec", "TableConfig", "TableModel",
           "holding_currents", "holding_force_q", "load_parameters", "load_table"]
