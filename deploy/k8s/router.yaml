# nginx in front of the replicas, with the router configuration that
# `make cluster` runs too (router.conf, generated from deploy/router.conf.template):
# requests for one volume id reach the same pod, so its caches stay warm there.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: voxlight-router
spec:
  replicas: 2                             # stateless: every router computes the same ring
  selector:
    matchLabels:
      app: voxlight-router
  template:
    metadata:
      labels:
        app: voxlight-router
    spec:
      securityContext:
        runAsNonRoot: true
        runAsUser: 101                    # the image's nginx user
        seccompProfile:
          type: RuntimeDefault
      containers:
        - name: nginx
          image: nginxinc/nginx-unprivileged:1.28-alpine   # >= 1.27.3 for `server ... resolve`
          ports:
            - name: http
              containerPort: 8080
          volumeMounts:
            - name: conf                  # replaces the image's default.conf; nginx.conf includes conf.d/*.conf
              mountPath: /etc/nginx/conf.d
          readinessProbe:
            tcpSocket:
              port: http
            periodSeconds: 5
          livenessProbe:
            tcpSocket:
              port: http
            periodSeconds: 10
          resources:
            requests:
              cpu: 100m
              memory: 64Mi
            limits:
              memory: 256Mi
          securityContext:
            allowPrivilegeEscalation: false
            capabilities:
              drop: [ALL]
      volumes:
        - name: conf
          configMap:
            name: voxlight-router
---
apiVersion: v1
kind: Service
metadata:
  name: voxlight-router
spec:
  selector:
    app: voxlight-router
  ports:
    - name: http
      port: 80
      targetPort: http
---
apiVersion: policy/v1
kind: PodDisruptionBudget
metadata:
  name: voxlight-router
spec:
  minAvailable: 1
  selector:
    matchLabels:
      app: voxlight-router
---
# The way in (TLS, a host name) through ingress-nginx; the router behind it does
# the volume hashing, so the Ingress only has to pass uploads, streams and
# WebSockets through unchanged.
apiVersion: networking.k8s.io/v1
kind: Ingress
metadata:
  name: voxlight
  annotations:
    nginx.ingress.kubernetes.io/proxy-body-size: "0"             # the router checks the upload limit
    nginx.ingress.kubernetes.io/proxy-request-buffering: "off"
    nginx.ingress.kubernetes.io/proxy-buffering: "off"           # /stream frames as they are refined
    nginx.ingress.kubernetes.io/proxy-read-timeout: "3600"       # open viewers' WebSockets
    nginx.ingress.kubernetes.io/proxy-send-timeout: "3600"
spec:
  ingressClassName: nginx
  tls:
    - hosts: [voxlight.example.org]
      secretName: voxlight-tls
  rules:
    - host: voxlight.example.org
      http:
        paths:
          - path: /
            pathType: Prefix
            backend:
              service:
                name: voxlight-router
                port:
                  name: http
