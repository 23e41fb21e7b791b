# GACGN grasp planner on Kubernetes: replicas of the image behind a headless Service, so that clients balance
# calls over the pods themselves (gRPC keeps long-lived HTTP/2 connections, which a ClusterIP Service would pin
# to one pod). Clients: GraspPlannerClient("dns:///gacgn.<namespace>.svc.cluster.local:50051", round_robin=True).
# Checked in the tests (tests/server/test_replicas.py) against the Kubernetes schemas with kubernetes-validate.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: gacgn
  labels:
    app.kubernetes.io/name: gacgn
spec:
  replicas: 2
  selector:
    matchLabels:
      app.kubernetes.io/name: gacgn
  template:
    metadata:
      labels:
        app.kubernetes.io/name: gacgn
    spec:
      # Longer than GACGN_GRACE_S: SIGTERM turns the pod NOT_SERVING and drains its calls for that long.
      terminationGracePeriodSeconds: 30
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
      containers:
        - name: gacgn-server
          image: gacgn-server:latest
          imagePullPolicy: IfNotPresent
          ports:
            - name: grpc
              containerPort: 50051
              protocol: TCP
          env:
            - name: GACGN_PROCESSES
              value: "2"
            - name: GACGN_GRACE_S
              value: "10"
            - name: GACGN_LOG_LEVEL
              value: INFO
          resources:
            # Two planner processes hold the models twice (about 1.4 GB at peak on the benchmark's request).
            requests:
              cpu: "2"
              memory: 2Gi
            limits:
              memory: 3Gi
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities:
              drop: ["ALL"]
          volumeMounts:
            - name: tmp
              mountPath: /tmp
          # The gRPC health service reports SERVING only once the models are loaded and warmed up.
          startupProbe:
            grpc:
              port: 50051
            periodSeconds: 5
            failureThreshold: 24
          readinessProbe:
            grpc:
              port: 50051
            periodSeconds: 5
          livenessProbe:
            grpc:
              port: 50051
            periodSeconds: 15
            timeoutSeconds: 5
            failureThreshold: 3
      volumes:
        - name: tmp
          emptyDir:
            medium: Memory
            sizeLimit: 256Mi
---
apiVersion: v1
kind: Service
metadata:
  name: gacgn
  labels:
    app.kubernetes.io/name: gacgn
spec:
  clusterIP: None
  selector:
    app.kubernetes.io/name: gacgn
  ports:
    - name: grpc
      port: 50051
      targetPort: grpc
      protocol: TCP
---
apiVersion: policy/v1
kind: PodDisruptionBudget
metadata:
  name: gacgn
spec:
  minAvailable: 1
  selector:
    matchLabels:
      app.kubernetes.io/name: gacgn
