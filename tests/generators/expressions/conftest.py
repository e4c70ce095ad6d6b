"""Shared settings of the expression and sketch tests."""
import pytest


@pytest.fixture(scope="session", autouse=True)
def single_threaded_blas():
    """The matrices here are small (7.6k x 160): one BLAS thread is fastest, and
    several threads thrash on the shared two-core test machine."""
    from threadpoolctl import threadpool_limits

    with threadpool_limits(limits=1, user_api="blas"):
        yield
