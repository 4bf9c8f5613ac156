import os
import sys

# tests import their helpers (netgen) directly
sys.path.insert(0, os.path.dirname(__file__))
