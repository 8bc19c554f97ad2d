# voxlight on Kubernetes: `kubectl apply -k deploy/k8s` (deploy/README.md, "Kubernetes").
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
namespace: voxlight          # deploy/router.py writes the pods' DNS names into router.conf from this
resources:
  - namespace.yaml
  - voxlight.yaml            # the replicas: StatefulSet, headless Service, shared volume, disruption budget
  - router.yaml              # nginx routing volumes to replicas, its Service and the Ingress
  - autoscaling.yaml         # replicas follow the render queue depth (prometheus-adapter)
configMapGenerator:
  - name: voxlight-router    # a new name (hash suffix) for each new router.conf rolls the router
    files:
      - router.conf          # generated from deploy/router.conf.template: python deploy/router.py k8s
images:
  - name: voxlight           # where your registry holds the NVIDIA image (deploy/Dockerfile, target nvidia)
    newName: registry.example.org/voxlight
    newTag: nvidia
