# Workers: `hairbake worker`, as many as the farm has cores to spare. A worker killed or
# frozen loses its claims when its lease (HAIRBAKE_LEASE, 30 s) expires; on SIGTERM it stops
# its bake (queued again) and hands back its leases.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: hairbake-worker
  labels:
    app.kubernetes.io/name: hairbake
    app.kubernetes.io/component: worker
spec:
  replicas: 3
  selector:
    matchLabels:
      app.kubernetes.io/name: hairbake
      app.kubernetes.io/component: worker
  template:
    metadata:
      labels:
        app.kubernetes.io/name: hairbake
        app.kubernetes.io/component: worker
    spec:
      terminationGracePeriodSeconds: 60
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        # The token file and the store's volume readable and writable by that user's group.
        fsGroup: 10001
      containers:
        - name: worker
          image: hairbake:latest
          args: ["worker", "--metrics-addr", "0.0.0.0:9090"]
          envFrom:
            - configMapRef:
                name: hairbake
          env:
            - name: PGPASSWORD
              valueFrom:
                secretKeyRef:
                  name: hairbake
                  key: pgpassword
          ports:
            - name: metrics
              containerPort: 9090
          livenessProbe:
            httpGet:
              path: /healthz
              port: metrics
            periodSeconds: 10
          resources:
            requests:
              cpu: "2"
              memory: 4Gi
            limits:
              memory: 8Gi
          volumeMounts:
            - name: store
              mountPath: /store
            - name: data
              mountPath: /var/lib/hairbake
      volumes:
        - name: store
          persistentVolumeClaim:
            claimName: hairbake-store
        - name: data
          emptyDir: {}
