"""optikit: design and check electric powertrains of heavy-duty battery-electric trucks.

Layers, following the data flow (imports point to earlier layers only):
``data`` -> ``components`` -> ``backward`` -> ``problems`` -> ``forward`` ->
``results`` -> ``cli``.
"""

__version__ = "0.1.0"
