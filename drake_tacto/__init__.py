"""drake-tacto: Drake simulation and learning with compliant tactile sensing modules."""

from pathlib import Path

__version__ = "0.1.0"

#: Repository root holding models/ and diagrams/ (the package is installed in editable mode).
PACKAGE_ROOT = Path(__file__).resolve().parent.parent
MODELS_DIR = PACKAGE_ROOT / "models"
DIAGRAMS_DIR = PACKAGE_ROOT / "diagrams"

if not (MODELS_DIR / "sdf").is_dir() or not DIAGRAMS_DIR.is_dir():
    raise ImportError(
        f"drake_tacto reads the models and scenes of its repository ({MODELS_DIR}, "
        f"{DIAGRAMS_DIR}), which this installation lacks: install it from a clone in "
        f"editable mode (`bash scripts/install.sh`, i.e. `pip install -e .`)"
    )
