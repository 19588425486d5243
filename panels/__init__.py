"""N-panel and preferences."""
from . import main, preferences

CLASSES = preferences.CLASSES + main.CLASSES
