# The gRPC balancer: HAProxy 2.6 with the session stick table
# (deploy/k8s/haproxy.cfg, turned into a ConfigMap by kustomization.yaml).
apiVersion: apps/v1
kind: Deployment
metadata:
  name: fibvla-haproxy
  labels:
    app.kubernetes.io/name: fibvla
    app.kubernetes.io/component: balancer
spec:
  # One: the stick table lives in this pod's memory. A second pod would not
  # know the first one's sessions (sharing it needs a `peers` section with
  # stable peer names, i.e. a StatefulSet). A restart loses the table: later
  # calls of open sessions land on any replica, which answers that it does
  # not know the session, and clients open new ones.
  replicas: 1
  strategy:
    # Never two balancers with two different tables at once.
    type: Recreate
  selector:
    matchLabels:
      app.kubernetes.io/name: fibvla
      app.kubernetes.io/component: balancer
  template:
    metadata:
      labels:
        app.kubernetes.io/name: fibvla
        app.kubernetes.io/component: balancer
      annotations:
        # HAProxy's built-in exporter (frontend admin in haproxy.cfg).
        prometheus.io/scrape: "true"
        prometheus.io/port: "8404"
        prometheus.io/path: /metrics
    spec:
      terminationGracePeriodSeconds: 45
      securityContext:
        runAsNonRoot: true
        # The haproxy user of the official image.
        runAsUser: 99
        runAsGroup: 99
      containers:
        - name: haproxy
          image: haproxy:2.6
          env:
            # Read by haproxy.cfg to build the replicas' SRV name.
            - name: POD_NAMESPACE
              valueFrom:
                fieldRef:
                  fieldPath: metadata.namespace
            - name: CLUSTER_DOMAIN
              value: cluster.local
          ports:
            - name: grpc
              containerPort: 50050
            - name: admin
              containerPort: 8404
          # 503 while no replica is ready: no traffic to a balancer with
          # nowhere to send it.
          readinessProbe:
            httpGet:
              path: /readyz
              port: admin
            periodSeconds: 5
          # TCP only: a fleet with no ready replica is no reason to restart
          # the balancer (and lose its stick table).
          livenessProbe:
            tcpSocket:
              port: admin
            periodSeconds: 10
          resources:
            requests:
              cpu: 250m
              memory: 128Mi
            limits:
              memory: 512Mi
          securityContext:
            allowPrivilegeEscalation: false
            capabilities:
              drop: ["ALL"]
          volumeMounts:
            - name: config
              mountPath: /usr/local/etc/haproxy/haproxy.cfg
              subPath: haproxy.cfg
              readOnly: true
      volumes:
        - name: config
          configMap:
            name: fibvla-haproxy
---
# Where gRPC clients connect: fibvla-haproxy:50050 (h2c). They send
# `x-fibvla-session: <id>` on every call after OpenSession.
apiVersion: v1
kind: Service
metadata:
  name: fibvla-haproxy
  labels:
    app.kubernetes.io/name: fibvla
    app.kubernetes.io/component: balancer
spec:
  # ClusterIP; robots outside the cluster need LoadBalancer or NodePort.
  type: ClusterIP
  selector:
    app.kubernetes.io/name: fibvla
    app.kubernetes.io/component: balancer
  ports:
    - name: grpc
      port: 50050
      targetPort: grpc
    - name: admin
      port: 8404
      targetPort: admin
