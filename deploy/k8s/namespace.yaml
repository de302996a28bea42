apiVersion: v1
kind: Namespace
metadata:
  name: capstan
  labels:
    # every pod here runs as non-root, without privilege escalation, capabilities dropped
    pod-security.kubernetes.io/enforce: restricted
