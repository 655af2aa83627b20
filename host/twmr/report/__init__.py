"""Reports: discrete vs continuous, sweeps and variants on the Dask engine, Monte Carlo, chapter 5, figures."""
