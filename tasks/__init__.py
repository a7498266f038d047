"""Prefect tasks of consistentex (installed as consistentex.tasks)."""
