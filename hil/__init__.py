"""kiln-hil: a hardware-in-the-loop rig for the MIMO sliding-mode kiln controller."""

from pathlib import Path

__version__ = "0.1.0"

#: The project root (where ``config/`` and ``dbc/`` live).
PROJECT_ROOT = Path(__file__).resolve().parent.parent
CONFIG_DIR = PROJECT_ROOT / "config"
SCENARIO_DIR = CONFIG_DIR / "scenarios"
DBC_PATH = PROJECT_ROOT / "dbc" / "kiln_hil.dbc"
