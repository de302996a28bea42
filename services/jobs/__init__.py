"""Use cases behind the Celery tasks: one delivery of a job, against stores passed in.

Between the numerical core (services.forcemodel, planning, anatomy, fitting) and the
Celery glue in worker/: a job module loads its inputs from the stores, runs the core and
writes the results back, safe under at-least-once delivery.
"""
