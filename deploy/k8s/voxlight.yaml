# The replicas: one pod per GPU (one GL context per process), stable names for
# the router's hash ring (voxlight-N.voxlight), one ReadWriteMany volume that
# every replica reads and writes (deploy/README.md, "The shared store").
#   kubectl -n voxlight create secret generic voxlight --from-literal=api-key=$(openssl rand -hex 16)
apiVersion: v1
kind: PersistentVolumeClaim
metadata:
  name: voxlight-data
spec:
  accessModes: [ReadWriteMany]          # every replica sees every upload (NFS, CephFS, EFS, Filestore, ...)
  resources:
    requests:
      storage: 100Gi
---
apiVersion: v1
kind: Service
metadata:
  name: voxlight                        # headless: pod DNS voxlight-N.voxlight, ready pods only
spec:
  clusterIP: None
  selector:
    app: voxlight
  ports:
    - name: http
      port: 8000
      targetPort: http
---
apiVersion: apps/v1
kind: StatefulSet
metadata:
  name: voxlight
spec:
  serviceName: voxlight
  # No `replicas`: the HorizontalPodAutoscaler (autoscaling.yaml) owns the count.
  podManagementPolicy: Parallel
  selector:
    matchLabels:
      app: voxlight
  template:
    metadata:
      labels:
        app: voxlight
      annotations:
        prometheus.io/scrape: "true"
        prometheus.io/port: "8000"
        prometheus.io/path: /metrics
    spec:
      nodeSelector:
        nvidia.com/gpu.present: "true"  # label set by NVIDIA GPU feature discovery (GPU operator)
      tolerations:
        - key: nvidia.com/gpu
          operator: Exists
          effect: NoSchedule
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        fsGroup: 10001
        seccompProfile:
          type: RuntimeDefault
      terminationGracePeriodSeconds: 60 # frames in flight finish; the router moves on meanwhile
      containers:
        - name: voxlight
          image: voxlight
          ports:
            - name: http
              containerPort: 8000
          env:
            - name: POD_IP
              valueFrom:
                fieldRef:
                  fieldPath: status.podIP
            - name: VOXLIGHT_REPLICA              # X-Voxlight-Replica and /healthz: this pod's address
              value: "$(POD_IP):8000"
            - name: VOXLIGHT_GPU_MEMORY_BUDGET    # bytes; leave headroom below the GPU's memory
              value: "12884901888"
            - name: VOXLIGHT_QUEUE_SIZE
              value: "16"
            - name: VOXLIGHT_MAX_UPLOAD_BYTES     # the router refuses larger uploads (python deploy/router.py k8s)
              value: "2147483648"
            - name: VOXLIGHT_TRUSTED_PROXIES      # the router pods' network: narrow it to your pod CIDR
              value: "10.0.0.0/8"                 # (X-Forwarded-For is believed from these addresses only)
            - name: VOXLIGHT_CORS_ORIGINS
              value: "https://viewer.example.org"
            - name: VOXLIGHT_API_KEY
              valueFrom:
                secretKeyRef:
                  name: voxlight
                  key: api-key
                  optional: true
            - name: HOME                          # driver and shader caches: the root filesystem is read-only
              value: /tmp
          resources:
            requests:
              cpu: "2"
              memory: 8Gi
              nvidia.com/gpu: 1
            limits:
              memory: 24Gi
              nvidia.com/gpu: 1
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities:
              drop: [ALL]
          volumeMounts:
            - name: data
              mountPath: /data
            - name: tmp
              mountPath: /tmp
          startupProbe:                   # the GL context and the store's index
            httpGet:
              path: /healthz
              port: http
            periodSeconds: 2
            failureThreshold: 90
          livenessProbe:                  # the process answers
            httpGet:
              path: /healthz
              port: http
            periodSeconds: 10
            timeoutSeconds: 3
            failureThreshold: 3
          readinessProbe:                 # the render thread is up; only ready pods join the ring
            httpGet:
              path: /readyz
              port: http
            periodSeconds: 5
            timeoutSeconds: 3
            failureThreshold: 2
      volumes:
        - name: data
          persistentVolumeClaim:
            claimName: voxlight-data
        - name: tmp
          emptyDir:
            sizeLimit: 8Gi                # uploads are spooled here while they arrive
---
apiVersion: policy/v1
kind: PodDisruptionBudget
metadata:
  name: voxlight
spec:
  maxUnavailable: 1                       # node drains move one replica's volumes at a time
  selector:
    matchLabels:
      app: voxlight
