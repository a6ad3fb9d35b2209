"""The controller interface, re-exported from :mod:`envs.model.ecu` (where it lives, below its users).

A controller file for ``evaluate.py --policy NAME=file.py`` may import it
from here or from ``envs.model.ecu``: they are the same classes.

>>> from envs.model.ecu import Controller as C
>>> Controller is C
True
"""

from envs.model.ecu import Controller, EcuObs, NoWsp

__all__ = ["Controller", "EcuObs", "NoWsp"]
