"""One module per ``grim-studio`` sub-command group; :mod:`grim_studio.cli` wires them."""
