"""The asv (airspeed velocity) suite of ctr_jax: the headline sweep workloads of `workloads.py`."""
