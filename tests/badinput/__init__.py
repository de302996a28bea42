"""Malformed-input corpus (files + ``requests.json``) and helpers shared by the hardening tests
(tests/test_security_*.py, test_badinput_*.py, test_faults_*.py, test_schemathesis_*.py)."""
