# clustrace on Kubernetes: the coordinator as a Job behind a Service, the workers as a
# Deployment whose replicas may change during a render. See deploy/README.md.
# The images are those of deploy/build-images.sh, pushed to a registry the cluster can pull.
apiVersion: v1
kind: Secret
metadata:
  name: clustrace-token
type: Opaque
stringData:
  token: change-me
---
apiVersion: v1
kind: Service
metadata:
  name: clustrace-coordinator
spec:
  selector:
    app: clustrace-coordinator
  ports:
    - name: grpc
      port: 7878
      targetPort: 7878
---
apiVersion: batch/v1
kind: Job
metadata:
  name: clustrace-render
spec:
  backoffLimit: 0
  template:
    metadata:
      labels:
        app: clustrace-coordinator
    spec:
      restartPolicy: Never
      securityContext:
        runAsNonRoot: true
        runAsUser: 65534
      containers:
        - name: coordinator
          image: clustrace-coordinator:latest
          args:
            - render
            - /scenes/cornell-box.gltf
            - -o
            - /out/image.exr
            - --stats-json
            - /out/stats.json
            - --listen
            - 0.0.0.0:7878
            - --min-workers
            - "2"
            - --verbose
          env:
            - name: CLUSTRACE_TOKEN
              valueFrom:
                secretKeyRef:
                  name: clustrace-token
                  key: token
          ports:
            - containerPort: 7878
              name: grpc
          readinessProbe:
            exec:
              command: ["/clustrace", "probe", "http://127.0.0.1:7878"]
            periodSeconds: 2
          resources:
            requests:
              cpu: "1"
              memory: 2Gi
          volumeMounts:
            - name: scenes
              mountPath: /scenes
              readOnly: true
            - name: out
              mountPath: /out
      volumes:
        - name: scenes
          persistentVolumeClaim:
            claimName: clustrace-scenes
        - name: out
          persistentVolumeClaim:
            claimName: clustrace-out
---
apiVersion: apps/v1
kind: Deployment
metadata:
  name: clustrace-worker
spec:
  replicas: 2
  selector:
    matchLabels:
      app: clustrace-worker
  template:
    metadata:
      labels:
        app: clustrace-worker
    spec:
      securityContext:
        runAsNonRoot: true
        runAsUser: 65534
      # SIGTERM drains: the worker finishes and returns its tasks, then exits.
      terminationGracePeriodSeconds: 60
      containers:
        - name: worker
          image: clustrace-worker:latest
          args:
            - --coordinator
            - http://clustrace-coordinator:7878
            - --threads
            - "2"
          env:
            - name: CLUSTRACE_TOKEN
              valueFrom:
                secretKeyRef:
                  name: clustrace-token
                  key: token
          # Ready while its coordinator answers (not a liveness probe: a finished job must not
          # restart the workers waiting for the next one).
          readinessProbe:
            exec:
              command:
                - /clustrace-worker
                - --check
                - --coordinator
                - http://clustrace-coordinator:7878
            periodSeconds: 10
            failureThreshold: 30
          resources:
            requests:
              cpu: "2"
              memory: 1Gi
            limits:
              cpu: "2"
