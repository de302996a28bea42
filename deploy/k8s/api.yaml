# The planning API: 2 replicas behind a ClusterIP Service (put an ingress with TLS in front).
# /livez restarts a process that stopped answering; /readyz takes a pod out of the Service
# while its Redis is unreachable or refuses writes (a Redis outage never restarts it).
apiVersion: v1
kind: Service
metadata:
  name: capstan-api
  labels:
    app.kubernetes.io/name: capstan-api
spec:
  selector:
    app.kubernetes.io/name: capstan-api
  ports:
    - name: http
      port: 8000
      targetPort: http
---
apiVersion: apps/v1
kind: Deployment
metadata:
  name: capstan-api
  labels:
    app.kubernetes.io/name: capstan-api
spec:
  replicas: 2
  selector:
    matchLabels:
      app.kubernetes.io/name: capstan-api
  template:
    metadata:
      labels:
        app.kubernetes.io/name: capstan-api
      annotations:
        prometheus.io/scrape: "true"
        prometheus.io/port: "8000"
        prometheus.io/path: /metrics
    spec:
      automountServiceAccountToken: false
      # preStop (5 s, the Service stops routing here) + uvicorn's graceful shutdown (10 s)
      terminationGracePeriodSeconds: 30
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001  # the image's capstan user
        runAsGroup: 10001
        fsGroup: 10001
        seccompProfile:
          type: RuntimeDefault
      containers:
        - name: api
          image: capstan
          command:
            - uvicorn
            - --factory
            - api.planning_app:create_app
            - --host
            - 0.0.0.0
            - --port
            - "8000"
            - --no-access-log
            - --timeout-graceful-shutdown
            - "10"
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
          ports:
            - name: http
              containerPort: 8000
          startupProbe:
            httpGet:
              path: /livez
              port: http
            periodSeconds: 5
            failureThreshold: 24
          livenessProbe:
            httpGet:
              path: /livez
              port: http
            periodSeconds: 10
            timeoutSeconds: 5
            failureThreshold: 3
          readinessProbe:
            httpGet:
              path: /readyz
              port: http
            periodSeconds: 5
            timeoutSeconds: 3
            failureThreshold: 2
          lifecycle:
            preStop:
              exec:
                command: ["sleep", "5"]
          resources:
            requests:
              cpu: 500m
              memory: 1Gi
            limits:
              cpu: "2"
              memory: 3Gi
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
        - name: data
          emptyDir:
            sizeLimit: 2Gi
        - name: tmp
          emptyDir:
            sizeLimit: 256Mi
---
apiVersion: policy/v1
kind: PodDisruptionBudget
metadata:
  name: capstan-api
spec:
  minAvailable: 1
  selector:
    matchLabels:
      app.kubernetes.io/name: capstan-api
