"""drake-tacto: Drake simulation and learning with compliant tactile sensing modules."""

from pathlib import Path

__version__ = "0.1.0"

#: Repository root holding models/ and diagrams/ (the package is installed in editable mode).
PACKAGE_ROOT = Path(__file__).resolve().parent.parent
MODELS_DIR = PACKAGE_ROOT / "models"
DIAGRAMS_DIR = PACKAGE_ROOT / "diagrams"
