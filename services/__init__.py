"""The render farm's stages, each runnable in-process (api and workers import this
package, never the other way round).

Importing it first points numba at the host's full vector width (`numba_target`),
since every compiled kernel of the flow and filter stages lives under it.
"""
from services.numba_target import use_full_vector_width

use_full_vector_width()
