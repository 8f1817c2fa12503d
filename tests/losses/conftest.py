"""The refiner tests' small phantom, for the SDF and refiner-identity tests here."""

from tests.register.conftest import camera, renderer, small_case, small_case_dir  # noqa: F401
