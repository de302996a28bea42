# Redocly CLI configuration for tests/test_openapi_lint.py, which lints both services' live
# OpenAPI documents. The recommended ruleset applies as is; every rule turned off below says
# why. Fix the documents (api/), not these rules.
extends:
  - recommended

rules:
  # Capstan has not chosen a licence for its API yet; the documents must not claim one.
  info-license: off
