# Fitting workers (queue fitting).
# No liveness probe: its check (a fresh heartbeat in Redis) fails during a Redis outage too,
# and restarting every worker then would only cut their running jobs short. The same check
# gates readiness, which is what a rolling update waits for.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: capstan-worker-fitting
  labels:
    app.kubernetes.io/name: capstan-worker-fitting
spec:
  replicas: 1
  selector:
    matchLabels:
      app.kubernetes.io/name: capstan-worker-fitting
  template:
    metadata:
      labels:
        app.kubernetes.io/name: capstan-worker-fitting
      annotations:
        prometheus.io/scrape: "true"
        prometheus.io/port: "9102"
        prometheus.io/path: /metrics
    spec:
      automountServiceAccountToken: false
      # SIGTERM hands a running fit back at once (worker/tasks_fitting.py): 30 s as in docker-compose.yml
      terminationGracePeriodSeconds: 30
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001  # the image's capstan user
        runAsGroup: 10001
        fsGroup: 10001
        seccompProfile:
          type: RuntimeDefault
      containers:
        - name: worker
          image: capstan
          command:
            - celery
            - -A
            - worker.celery_app
            - worker
            - -Q
            - fitting
            - -c
            - "1"
            - -n
            - fitting@%h
            - --without-gossip
            - --without-mingle
            - -l
            - info
          envFrom:
            - configMapRef:
                name: capstan-config
          env:
            - name: CAPSTAN_REDIS_PASSWORD
              valueFrom:
                secretKeyRef:
                  name: capstan-redis
                  key: password
            - name: REDIS_URL
              value: redis://:$(CAPSTAN_REDIS_PASSWORD)@capstan-redis:6379/0
            - name: CAPSTAN_WORKER_METRICS_PORT
              value: "9102"
            - name: CAPSTAN_WORKER_METRICS_HOST
              value: 0.0.0.0
          ports:
            - name: metrics
              containerPort: 9102
          startupProbe:
            exec:
              command: ["python", "-m", "worker.healthcheck", "fitting"]
            # the first start compiles the numerical kernels (minutes on a small node)
            periodSeconds: 10
            timeoutSeconds: 5
            failureThreshold: 60
          readinessProbe:
            exec:
              command: ["python", "-m", "worker.healthcheck", "fitting"]
            periodSeconds: 10
            timeoutSeconds: 5
            failureThreshold: 3
          resources:
            requests:
              cpu: "500m"
              memory: 1Gi
            limits:
              cpu: "1"
              memory: 2Gi
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities:
              drop: ["ALL"]
          volumeMounts:
            - name: data
              mountPath: /data
            - name: tmp
              mountPath: /tmp
      volumes:
        # compiled kernels and local copies of prepared anatomies (CAPSTAN_PREPARED_CACHE_MAX_BYTES)
        - name: data
          emptyDir:
            sizeLimit: 2Gi
        - name: tmp
          emptyDir:
            sizeLimit: 256Mi
