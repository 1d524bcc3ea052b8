"""numba's target: 512-bit vectors on AVX-512 hosts, nothing changed elsewhere."""
import os

import numba

from services.numba_target import full_width_features


def test_an_avx512_host_keeps_its_features_and_drops_the_256_bit_preference():
    features = full_width_features({"avx512f": True, "avx2": True, "sse4.2": True, "amx-tile": False})
    assert features.split(",") == ["-amx-tile", "+avx2", "+avx512f", "+sse4.2", "-prefer-256-bit"]


def test_a_host_without_avx512_is_left_as_it_is():
    assert full_width_features({"avx2": True, "avx512f": False}) is None
    assert full_width_features({"avx2": True}) is None


def test_numba_compiles_for_what_the_services_package_chose():
    # importing any service set it (or the user did); numba reads the same
    assert numba.core.config.CPU_FEATURES == os.environ.get("NUMBA_CPU_FEATURES")
