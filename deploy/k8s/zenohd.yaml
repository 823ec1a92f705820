# The Zenoh router the replicas join as clients, and Zenoh robots connect to
# (tcp/fibvla-zenohd:7447). The same release as the server's zenoh crate.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: fibvla-zenohd
  labels:
    app.kubernetes.io/name: fibvla
    app.kubernetes.io/component: zenohd
spec:
  replicas: 1
  selector:
    matchLabels:
      app.kubernetes.io/name: fibvla
      app.kubernetes.io/component: zenohd
  template:
    metadata:
      labels:
        app.kubernetes.io/name: fibvla
        app.kubernetes.io/component: zenohd
    spec:
      containers:
        - name: zenohd
          image: eclipse/zenoh:1.10.2
          # As in docker/compose.yaml: the image's entrypoint is zenohd.
          # No multicast scouting: pods do not share a multicast domain.
          args: ["--listen", "tcp/0.0.0.0:7447", "--no-multicast-scouting"]
          ports:
            - name: zenoh
              containerPort: 7447
          readinessProbe:
            tcpSocket:
              port: zenoh
            periodSeconds: 5
          livenessProbe:
            tcpSocket:
              port: zenoh
            periodSeconds: 10
          resources:
            requests:
              cpu: 250m
              memory: 128Mi
            limits:
              memory: 512Mi
---
apiVersion: v1
kind: Service
metadata:
  name: fibvla-zenohd
  labels:
    app.kubernetes.io/name: fibvla
    app.kubernetes.io/component: zenohd
spec:
  # ClusterIP; robots outside the cluster need LoadBalancer or NodePort.
  type: ClusterIP
  selector:
    app.kubernetes.io/name: fibvla
    app.kubernetes.io/component: zenohd
  ports:
    - name: zenoh
      port: 7447
      targetPort: zenoh
