# nginx in front of the StatefulSet: requests for one volume id always reach
# the same pod (consistent hashing), so that pod's illumination caches stay warm.
apiVersion: v1
kind: ConfigMap
metadata:
  name: voxlight-router
data:
  default.conf: |
    resolver kube-dns.kube-system.svc.cluster.local valid=10s;
    map $uri $voxlight_key {
        ~^/volumes/(?<vid>[A-Za-z0-9_-]+)  $vid;
        default                            $request_id;
    }
    map $http_upgrade $connection_upgrade { default upgrade; '' close; }
    # `resolve` (nginx >= 1.27.3) re-resolves pod names, so the router starts before the pods;
    # names are fully qualified: change "default" if you deploy to another namespace.
    upstream voxlight {
        zone voxlight 64k;
        hash $voxlight_key consistent;
        server voxlight-0.voxlight.default.svc.cluster.local:8000 resolve max_fails=2 fail_timeout=10s;
        server voxlight-1.voxlight.default.svc.cluster.local:8000 resolve max_fails=2 fail_timeout=10s;
    }
    server {
        listen 8080;
        client_max_body_size 1g;
        location / {
            proxy_pass http://voxlight;
            proxy_http_version 1.1;
            proxy_set_header Host $host;
            proxy_set_header Upgrade $http_upgrade;
            proxy_set_header Connection $connection_upgrade;
            proxy_read_timeout 300s;
            proxy_buffering off;
            proxy_request_buffering off;
            proxy_next_upstream error timeout http_503;
        }
    }
---
apiVersion: apps/v1
kind: Deployment
metadata:
  name: voxlight-router
spec:
  replicas: 2
  selector: { matchLabels: { app: voxlight-router } }
  template:
    metadata:
      labels: { app: voxlight-router }
    spec:
      containers:
        - name: nginx
          image: nginx:1.27-alpine
          ports: [{ name: http, containerPort: 8080 }]
          volumeMounts: [{ name: conf, mountPath: /etc/nginx/conf.d }]
          readinessProbe: { tcpSocket: { port: http }, periodSeconds: 5 }
          resources: { requests: { cpu: 100m, memory: 64Mi } }
      volumes:
        - name: conf
          configMap: { name: voxlight-router }
---
apiVersion: v1
kind: Service
metadata:
  name: voxlight-router
spec:
  selector: { app: voxlight-router }
  ports: [{ name: http, port: 80, targetPort: http }]
