# Planning workers (queue planning), scaled by the HorizontalPodAutoscaler below.
# No liveness probe: its check (a fresh heartbeat in Redis) fails during a Redis outage too,
# and restarting every worker then would only cut their running jobs short. The same check
# gates readiness, which is what a rolling update waits for.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: capstan-worker-planning
  labels:
    app.kubernetes.io/name: capstan-worker-planning
spec:
  replicas: 2
  selector:
    matchLabels:
      app.kubernetes.io/name: capstan-worker-planning
  template:
    metadata:
      labels:
        app.kubernetes.io/name: capstan-worker-planning
      annotations:
        prometheus.io/scrape: "true"
        prometheus.io/port: "9102"
        prometheus.io/path: /metrics
    spec:
      automountServiceAccountToken: false
      # SIGTERM hands running plans back at once; an anatomy preparation runs to its end (seconds at the upload caps) and one cut short is re-sent once its lease lapses: 120 s as in docker-compose.yml
      terminationGracePeriodSeconds: 120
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
            - planning
            - -c
            - "2"
            - -n
            - planning@%h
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
              command: ["python", "-m", "worker.healthcheck", "planning"]
            # the first start compiles the numerical kernels (minutes on a small node)
            periodSeconds: 10
            timeoutSeconds: 5
            failureThreshold: 60
          readinessProbe:
            exec:
              command: ["python", "-m", "worker.healthcheck", "planning"]
            periodSeconds: 10
            timeoutSeconds: 5
            failureThreshold: 3
          resources:
            requests:
              cpu: "1"
              memory: 2Gi
            limits:
              cpu: "2"
              memory: 6Gi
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
            sizeLimit: 8Gi
        - name: tmp
          emptyDir:
            sizeLimit: 256Mi
---
# More planning workers while they are busy: planning is CPU-bound, so CPU use is the queue's
# pressure. Scale-down waits 10 minutes; a worker stopped meanwhile hands its plans back
# (they resume elsewhere from their best cost).
apiVersion: autoscaling/v2
kind: HorizontalPodAutoscaler
metadata:
  name: capstan-worker-planning
spec:
  scaleTargetRef:
    apiVersion: apps/v1
    kind: Deployment
    name: capstan-worker-planning
  minReplicas: 1
  maxReplicas: 8
  metrics:
    - type: Resource
      resource:
        name: cpu
        target:
          type: Utilization
          averageUtilization: 70
  behavior:
    scaleDown:
      stabilizationWindowSeconds: 600
