# lidarseg on Kubernetes: `kubectl apply -f deploy/k8s/` (see deploy/README.md, "Kubernetes").
#
# Two Deployments over one model-store volume:
#   lidarseg        the serving replicas (scaled by the HorizontalPodAutoscaler); the store is
#                   mounted read-only and no admin token is set, so /calibrate answers 403 here;
#   lidarseg-admin  exactly one replica that holds LIDARSEG_ADMIN_TOKEN and mounts the store
#                   read-write: the one writer. Every replica follows its publishes by polling
#                   the profiles' ACTIVE files (LIDARSEG_RELOAD_INTERVAL_S).
# Memory figures are measured (bench/overload.py, 64 clients on the OS1-64 scan): the worker
# process peaked at 259 MiB, each pipeline process at 192-306 MiB (RSS, shared pages counted
# in each), 491-518 MiB proportional set size for the whole pod at the end.
apiVersion: v1
kind: PersistentVolumeClaim
metadata:
  name: lidarseg-model-store
  labels: {app.kubernetes.io/name: lidarseg}
spec:
  # ReadWriteMany: read by every serving pod, written by the admin pod (e.g. NFS or CephFS).
  accessModes: [ReadWriteMany]
  resources:
    requests:
      storage: 2Gi
---
apiVersion: apps/v1
kind: Deployment
metadata:
  name: lidarseg
  labels: {app.kubernetes.io/name: lidarseg, app.kubernetes.io/component: serving}
spec:
  replicas: 2
  selector:
    matchLabels: {app.kubernetes.io/name: lidarseg, app.kubernetes.io/component: serving}
  strategy:
    type: RollingUpdate
    rollingUpdate: {maxUnavailable: 0, maxSurge: 1}
  template:
    metadata:
      labels: {app.kubernetes.io/name: lidarseg, app.kubernetes.io/component: serving}
    spec:
      # SIGTERM: in-flight requests get LIDARSEG_GRACEFUL_SHUTDOWN_S (10 s), then the worker
      # and its pipeline processes exit; 30 s leaves room for the endpoint removal to spread.
      terminationGracePeriodSeconds: 30
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        fsGroup: 10001
      containers:
        - name: lidarseg
          image: lidarseg:latest
          imagePullPolicy: IfNotPresent
          args: [lidarseg, serve, --host, 0.0.0.0, --port, "8000", --store, /srv/model_store]
          ports:
            - {name: http, containerPort: 8000}
          env:
            - {name: LIDARSEG_STORE, value: /srv/model_store}
            # The container sees the node's cores: size the pipeline to the CPU request.
            - {name: LIDARSEG_PIPELINE_SLOTS, value: "2"}
            - {name: LIDARSEG_MAX_QUEUE_MS, value: "100"}
            - {name: LIDARSEG_SCAN_CPU_BUDGET_S, value: "1.5"}
            # A pipeline process above this after a scan (e.g. a 2M-point one) is replaced.
            - {name: LIDARSEG_SLOT_MAX_RSS_MIB, value: "384"}
            - {name: LIDARSEG_RELOAD_INTERVAL_S, value: "1"}
            - {name: LIDARSEG_SEED_STORE, value: "0"}  # read-only: the admin pod seeds it
            - {name: OMP_NUM_THREADS, value: "1"}
          resources:
            requests: {cpu: "2", memory: 768Mi}
            limits: {memory: 1536Mi}
          startupProbe:
            httpGet: {path: /readyz, port: http}
            periodSeconds: 2
            failureThreshold: 60
          readinessProbe:
            httpGet: {path: /readyz, port: http}
            periodSeconds: 5
            timeoutSeconds: 2
            failureThreshold: 2
          livenessProbe:
            httpGet: {path: /healthz, port: http}
            periodSeconds: 10
            timeoutSeconds: 2
            failureThreshold: 3
          volumeMounts:
            - {name: model-store, mountPath: /srv/model_store, readOnly: true}
      volumes:
        - name: model-store
          persistentVolumeClaim: {claimName: lidarseg-model-store, readOnly: true}
---
apiVersion: apps/v1
kind: Deployment
metadata:
  name: lidarseg-admin
  labels: {app.kubernetes.io/name: lidarseg, app.kubernetes.io/component: admin}
spec:
  replicas: 1  # the one writer of the store: never scale this one
  strategy:
    type: Recreate  # never two writers, not even during a roll-out
  selector:
    matchLabels: {app.kubernetes.io/name: lidarseg, app.kubernetes.io/component: admin}
  template:
    metadata:
      labels: {app.kubernetes.io/name: lidarseg, app.kubernetes.io/component: admin}
    spec:
      terminationGracePeriodSeconds: 60  # a refit in progress may finish
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        fsGroup: 10001
      containers:
        - name: lidarseg
          image: lidarseg:latest
          imagePullPolicy: IfNotPresent
          args: [lidarseg, serve, --host, 0.0.0.0, --port, "8000", --store, /srv/model_store]
          ports:
            - {name: http, containerPort: 8000}
          env:
            - {name: LIDARSEG_STORE, value: /srv/model_store}
            - {name: LIDARSEG_PIPELINE_SLOTS, value: "1"}
            - {name: LIDARSEG_GRACEFUL_SHUTDOWN_S, value: "45"}
            - name: LIDARSEG_ADMIN_TOKEN
              valueFrom:
                secretKeyRef: {name: lidarseg-admin, key: token}
          resources:
            requests: {cpu: "1", memory: 768Mi}
            limits: {memory: 2Gi}  # refits hold the uploaded scans and their features
          readinessProbe:
            httpGet: {path: /readyz, port: http}
            periodSeconds: 5
          livenessProbe:
            httpGet: {path: /healthz, port: http}
            periodSeconds: 10
            timeoutSeconds: 2
            failureThreshold: 3
          volumeMounts:
            - {name: model-store, mountPath: /srv/model_store}
      volumes:
        - name: model-store
          persistentVolumeClaim: {claimName: lidarseg-model-store}
---
apiVersion: v1
kind: Service
metadata:
  name: lidarseg
  labels: {app.kubernetes.io/name: lidarseg}
spec:
  selector: {app.kubernetes.io/name: lidarseg, app.kubernetes.io/component: serving}
  ports:
    - {name: http, port: 8000, targetPort: http}
---
apiVersion: v1
kind: Service
metadata:
  name: lidarseg-admin
  labels: {app.kubernetes.io/name: lidarseg}
spec:
  selector: {app.kubernetes.io/name: lidarseg, app.kubernetes.io/component: admin}
  ports:
    - {name: http, port: 8000, targetPort: http}
---
apiVersion: autoscaling/v2
kind: HorizontalPodAutoscaler
metadata:
  name: lidarseg
  labels: {app.kubernetes.io/name: lidarseg}
spec:
  scaleTargetRef: {apiVersion: apps/v1, kind: Deployment, name: lidarseg}
  minReplicas: 2
  maxReplicas: 20
  metrics:
    # A worker refuses what it cannot serve in time (503 + Retry-After): CPU is the signal
    # that it is near that point.
    - type: Resource
      resource:
        name: cpu
        target: {type: Utilization, averageUtilization: 70}
  behavior:
    scaleDown:
      stabilizationWindowSeconds: 300
---
apiVersion: policy/v1
kind: PodDisruptionBudget
metadata:
  name: lidarseg
  labels: {app.kubernetes.io/name: lidarseg}
spec:
  minAvailable: 1
  selector:
    matchLabels: {app.kubernetes.io/name: lidarseg, app.kubernetes.io/component: serving}
