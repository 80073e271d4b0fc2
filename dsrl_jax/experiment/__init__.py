"""The host layer: run folders, the CLI, comparisons across shield modes, process
pools and signals, training across JAX processes, figures and machine records.

``import dsrl_jax`` loads none of it; the numerical core never imports it.
"""
