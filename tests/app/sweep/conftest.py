"""One local Dask cluster (two worker processes) for the sweep's tests."""

import pytest


@pytest.fixture(scope="package")
def client():
    from dask.distributed import Client, LocalCluster

    cluster = LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=":0")
    c = Client(cluster)
    yield c
    c.close()
    cluster.close()
