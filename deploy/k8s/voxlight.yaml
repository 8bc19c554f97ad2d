# voxlight on Kubernetes: one pod per GPU (StatefulSet, stable names for the
# consistent-hash router in router.yaml), one shared data volume for uploads.
#   kubectl create secret generic voxlight --from-literal=api-key=$(openssl rand -hex 16)
#   kubectl apply -k deploy/k8s
apiVersion: v1
kind: PersistentVolumeClaim
metadata:
  name: voxlight-data
spec:
  accessModes: [ReadWriteMany]          # every replica sees every upload
  resources: { requests: { storage: 50Gi } }
---
apiVersion: v1
kind: Service
metadata:
  name: voxlight                        # headless: pod DNS voxlight-N.voxlight
spec:
  clusterIP: None
  selector: { app: voxlight }
  ports: [{ name: http, port: 8000 }]
---
apiVersion: apps/v1
kind: StatefulSet
metadata:
  name: voxlight
spec:
  serviceName: voxlight
  replicas: 2                           # keep router.yaml's upstream list in step
  podManagementPolicy: Parallel
  selector: { matchLabels: { app: voxlight } }
  template:
    metadata:
      labels: { app: voxlight }
      annotations: { prometheus.io/scrape: "true", prometheus.io/port: "8000", prometheus.io/path: /metrics }
    spec:
      securityContext: { runAsUser: 10001, runAsNonRoot: true, fsGroup: 10001 }
      containers:
        - name: voxlight
          image: voxlight:latest
          ports: [{ name: http, containerPort: 8000 }]
          env:
            - { name: VOXLIGHT_GL_BACKEND, value: egl }
            - { name: VOXLIGHT_GPU_MEMORY_BUDGET, value: "12884901888" }   # 12 GiB
            - { name: VOXLIGHT_QUEUE_SIZE, value: "16" }
            - { name: VOXLIGHT_MAX_UPLOAD_BYTES, value: "1073741824" }
            - { name: VOXLIGHT_CORS_ORIGINS, value: "https://viewer.example.org" }
            - name: VOXLIGHT_API_KEY
              valueFrom: { secretKeyRef: { name: voxlight, key: api-key, optional: true } }
            - { name: NVIDIA_DRIVER_CAPABILITIES, value: "graphics,compute,utility" }
          resources:
            requests: { cpu: "2", memory: 8Gi }
            limits: { memory: 24Gi, nvidia.com/gpu: 1 }
          volumeMounts: [{ name: data, mountPath: /data }]
          startupProbe:                     # GL context + data directory load
            httpGet: { path: /healthz, port: http }
            periodSeconds: 2
            failureThreshold: 60
          livenessProbe:
            httpGet: { path: /healthz, port: http }
            periodSeconds: 10
          readinessProbe:                   # /readyz needs the key when one is set
            exec:
              command:
                - python
                - -c
                - |
                  import os, urllib.request
                  r = urllib.request.Request("http://127.0.0.1:8000/readyz")
                  k = os.environ.get("VOXLIGHT_API_KEY")
                  if k: r.add_header("Authorization", "Bearer " + k)
                  urllib.request.urlopen(r, timeout=3)
            periodSeconds: 10
            timeoutSeconds: 5
      volumes:
        - name: data
          persistentVolumeClaim: { claimName: voxlight-data }
