"""Prefect flows of consistentex (installed as consistentex.flows)."""
