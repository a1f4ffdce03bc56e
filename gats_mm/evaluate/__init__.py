"""Evaluations: each reads held-out data only and returns a JSON-ready dict."""
