# The fibvla serve replicas: a headless Service (per-pod DNS and the SRV
# records HAProxy discovers them by), a plain Service for openpi clients,
# the StatefulSet and a PodDisruptionBudget.
apiVersion: v1
kind: Service
metadata:
  name: fibvla-replicas
  labels:
    app.kubernetes.io/name: fibvla
    app.kubernetes.io/component: replica
spec:
  clusterIP: None
  # Loading and draining pods stay in DNS: HAProxy's own /readyz check
  # decides where new sessions go, and a draining pod must stay reachable
  # for the sessions stuck to it until it exits.
  publishNotReadyAddresses: true
  selector:
    app.kubernetes.io/name: fibvla
    app.kubernetes.io/component: replica
  ports:
    # The port names make the SRV records _grpc._tcp.fibvla-replicas...
    - name: grpc
      port: 50051
      targetPort: grpc
    - name: http
      port: 8080
      targetPort: http
    - name: openpi
      port: 8000
      targetPort: openpi
---
# openpi clients need no balancer: one websocket connection is one session,
# so connection-level balancing keeps it on its replica. Only ready pods
# get new connections; a draining pod keeps the ones it has.
apiVersion: v1
kind: Service
metadata:
  name: fibvla-openpi
  labels:
    app.kubernetes.io/name: fibvla
    app.kubernetes.io/component: replica
spec:
  selector:
    app.kubernetes.io/name: fibvla
    app.kubernetes.io/component: replica
  ports:
    - name: openpi
      port: 8000
      targetPort: openpi
---
# A StatefulSet rather than a Deployment: a session's history lives in one
# replica's memory and HAProxy's stick table names the replica that holds
# it. Stable pod names give each replica a stable id (FIBVLA_REPLICA, logs,
# the x-fibvla-replica header), stable DNS names (the SRV targets HAProxy's
# server-template keeps in the same slot when a pod's IP changes), and a
# deterministic scale-down (the highest ordinal drains first). Nothing is
# persistent: no volume claims; a restarted pod starts with no sessions.
apiVersion: apps/v1
kind: StatefulSet
metadata:
  name: fibvla
  labels:
    app.kubernetes.io/name: fibvla
    app.kubernetes.io/component: replica
spec:
  serviceName: fibvla-replicas
  # The HPA (hpa.yaml) owns the count once it runs; `kubectl apply` resets
  # it to this until the HPA acts again.
  replicas: 3
  # Pods are independent: start and stop them together, not one by one
  # (OrderedReady would make each scale-up wait for every model load).
  podManagementPolicy: Parallel
  updateStrategy:
    type: RollingUpdate
  selector:
    matchLabels:
      app.kubernetes.io/name: fibvla
      app.kubernetes.io/component: replica
  template:
    metadata:
      labels:
        app.kubernetes.io/name: fibvla
        app.kubernetes.io/component: replica
      annotations:
        # /metrics needs an API key when [auth] api_keys is set; then scrape
        # with a bearer token instead of these annotations.
        prometheus.io/scrape: "true"
        prometheus.io/port: "8080"
        prometheus.io/path: /metrics
    spec:
      # Above FIBVLA_DRAIN_TIMEOUT_S (30): the drain itself, then closing
      # the sessions still open and the transports, before SIGKILL.
      terminationGracePeriodSeconds: 45
      # No preStop hook: on SIGTERM the server itself turns /readyz to 503,
      # refuses new sessions and keeps serving the open ones.
      securityContext:
        runAsNonRoot: true
        # The fibvla user of docker/Dockerfile.
        runAsUser: 10001
        runAsGroup: 10001
        fsGroup: 10001
      affinity:
        podAntiAffinity:
          # Spread replicas over nodes when there are enough of them.
          preferredDuringSchedulingIgnoredDuringExecution:
            - weight: 100
              podAffinityTerm:
                topologyKey: kubernetes.io/hostname
                labelSelector:
                  matchLabels:
                    app.kubernetes.io/name: fibvla
                    app.kubernetes.io/component: replica
      # GPU nodes (docker/Dockerfile.cuda image): uncomment, and the
      # nvidia.com/gpu limit below.
      # nodeSelector:
      #   nvidia.com/gpu.present: "true"
      # tolerations:
      #   - key: nvidia.com/gpu
      #     operator: Exists
      #     effect: NoSchedule
      containers:
        - name: fibvla
          # docker build -f docker/Dockerfile -t fibvla-serve . (CPU), or
          # fibvla-serve:cuda from docker/Dockerfile.cuda; set the registry
          # with `kustomize edit set image fibvla-serve=REGISTRY/fibvla-serve:TAG`.
          image: fibvla-serve:latest
          imagePullPolicy: IfNotPresent
          # The image's ENV already binds gRPC, HTTP and openpi on 0.0.0.0.
          env:
            - name: FIBVLA_REPLICA
              valueFrom:
                fieldRef:
                  fieldPath: metadata.name
            - name: FIBVLA_DRAIN_TIMEOUT_S
              value: "30"
            # On SIGTERM the pod hands its gRPC sessions through the
            # balancer to the other replicas (docs/fleet.md, Handoff).
            - name: FIBVLA_HANDOFF_TO
              value: http://fibvla-haproxy:50050
            - name: FIBVLA_ZENOH_MODE
              value: client
            - name: FIBVLA_ZENOH_CONNECT
              value: tcp/fibvla-zenohd:7447
            # One replica of the Zenoh fleet (docs/fleet.md).
            - name: FIBVLA_ZENOH_FLEET
              value: "true"
            # On SIGTERM its Zenoh sessions move to the other live replicas.
            - name: FIBVLA_ZENOH_HANDOFF
              value: "true"
            # A Zenoh client does not listen; the router does.
            - name: FIBVLA_ZENOH_LISTEN
              value: ""
            - name: FIBVLA_LOG_FORMAT
              value: json
            # CUDA image: it sets FIBVLA_DEVICE=cuda itself. A checkpoint
            # other than the embedded model: mount it and set
            # FIBVLA_CHECKPOINT.
            # - name: FIBVLA_CHECKPOINT
            #   value: /models/NAME
          ports:
            - name: grpc
              containerPort: 50051
            - name: http
              containerPort: 8080
            - name: openpi
              containerPort: 8000
          # The HTTP port binds only once the model is loaded: the startup
          # probe waits for it (up to 5 min here; raise failureThreshold for a
          # large checkpoint) before liveness starts counting.
          startupProbe:
            httpGet:
              path: /healthz
              port: http
            periodSeconds: 5
            failureThreshold: 60
          livenessProbe:
            httpGet:
              path: /healthz
              port: http
            periodSeconds: 10
            timeoutSeconds: 3
            failureThreshold: 3
          # 503 while warming up and while draining after SIGTERM.
          readinessProbe:
            httpGet:
              path: /readyz
              port: http
            periodSeconds: 2
            timeoutSeconds: 2
            failureThreshold: 1
          resources:
            # The embedded model is small; a pi0-sized checkpoint on CPU needs
            # several GiB more. No CPU limit: throttling the model thread
            # shows up directly as latency.
            requests:
              cpu: "2"
              memory: 1Gi
            limits:
              memory: 4Gi
              # CUDA image (docker/Dockerfile.cuda) on a GPU node:
              # nvidia.com/gpu: 1
          securityContext:
            allowPrivilegeEscalation: false
            capabilities:
              drop: ["ALL"]
          volumeMounts:
            - name: cache
              mountPath: /home/fibvla/.cache
      volumes:
        # XDG_CACHE_HOME of the image; scratch, lost with the pod.
        - name: cache
          emptyDir: {}
---
# Voluntary evictions (node drains) take one replica at a time, so its
# sessions' robots can reopen on the others.
apiVersion: policy/v1
kind: PodDisruptionBudget
metadata:
  name: fibvla
  labels:
    app.kubernetes.io/name: fibvla
    app.kubernetes.io/component: replica
spec:
  maxUnavailable: 1
  selector:
    matchLabels:
      app.kubernetes.io/name: fibvla
      app.kubernetes.io/component: replica
