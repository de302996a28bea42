# The store and broker: one Redis with AOF (everysec) on a PersistentVolumeClaim, noeviction,
# and a password from the Secret capstan-redis (key: password).
apiVersion: v1
kind: Service
metadata:
  name: capstan-redis
  labels:
    app.kubernetes.io/name: capstan-redis
spec:
  clusterIP: None
  selector:
    app.kubernetes.io/name: capstan-redis
  ports:
    - name: redis
      port: 6379
      targetPort: redis
---
apiVersion: apps/v1
kind: StatefulSet
metadata:
  name: capstan-redis
  labels:
    app.kubernetes.io/name: capstan-redis
spec:
  serviceName: capstan-redis
  replicas: 1
  selector:
    matchLabels:
      app.kubernetes.io/name: capstan-redis
  template:
    metadata:
      labels:
        app.kubernetes.io/name: capstan-redis
    spec:
      automountServiceAccountToken: false
      # AOF everysec: at most a second of writes to flush on SIGTERM
      terminationGracePeriodSeconds: 30
      securityContext:
        runAsNonRoot: true
        runAsUser: 999  # the image's redis user
        runAsGroup: 999
        fsGroup: 999
        seccompProfile:
          type: RuntimeDefault
      containers:
        - name: redis
          image: redis:7.2
          args:
            - redis-server
            - --appendonly
            - "yes"
            - --appendfsync
            - everysec
            - --maxmemory-policy
            - noeviction
            - --save
            - ""
            - --dir
            - /data
            - --requirepass
            - $(REDIS_PASSWORD)
          env:
            - name: REDIS_PASSWORD
              valueFrom:
                secretKeyRef:
                  name: capstan-redis
                  key: password
            - name: REDISCLI_AUTH  # redis-cli (the probes) reads the password from here
              valueFrom:
                secretKeyRef:
                  name: capstan-redis
                  key: password
          ports:
            - name: redis
              containerPort: 6379
          readinessProbe:
            exec:
              command: ["redis-cli", "ping"]
            periodSeconds: 5
            timeoutSeconds: 3
          livenessProbe:
            exec:
              command: ["redis-cli", "ping"]
            # loading a large AOF after a restart answers LOADING for a while
            initialDelaySeconds: 30
            periodSeconds: 10
            timeoutSeconds: 5
            failureThreshold: 6
          resources:
            requests:
              cpu: 250m
              memory: 1Gi
            limits:
              cpu: "1"
              memory: 4Gi
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities:
              drop: ["ALL"]
          volumeMounts:
            - name: redis-data
              mountPath: /data
  volumeClaimTemplates:
    - metadata:
        name: redis-data
      spec:
        accessModes: ["ReadWriteOnce"]
        resources:
          requests:
            storage: 20Gi
