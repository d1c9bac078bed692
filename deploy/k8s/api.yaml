# API nodes: `hairbake serve --workers 0` behind one Service. Any node answers for any bake.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: hairbake-api
  labels:
    app.kubernetes.io/name: hairbake
    app.kubernetes.io/component: api
spec:
  replicas: 2
  selector:
    matchLabels:
      app.kubernetes.io/name: hairbake
      app.kubernetes.io/component: api
  template:
    metadata:
      labels:
        app.kubernetes.io/name: hairbake
        app.kubernetes.io/component: api
    spec:
      # SIGTERM: open requests get --shutdown-deadline (20 s) to finish.
      terminationGracePeriodSeconds: 30
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        # The token file and the store's volume readable and writable by that user's group.
        fsGroup: 10001
      containers:
        - name: api
          image: hairbake:latest
          args: ["serve", "--addr", "0.0.0.0:8080", "--workers", "0", "--token-file", "/etc/hairbake/token"]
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
            - name: http
              containerPort: 8080
          livenessProbe:
            httpGet:
              path: /healthz
              port: http
            periodSeconds: 10
          readinessProbe:
            httpGet:
              path: /readyz
              port: http
            periodSeconds: 5
          resources:
            requests:
              cpu: "1"
              memory: 2Gi
            limits:
              memory: 8Gi
          volumeMounts:
            - name: store
              mountPath: /store
            - name: token
              mountPath: /etc/hairbake
              readOnly: true
            - name: data
              mountPath: /var/lib/hairbake
      volumes:
        - name: store
          persistentVolumeClaim:
            claimName: hairbake-store
        - name: token
          secret:
            secretName: hairbake
            items:
              - key: token
                path: token
                mode: 0440
        - name: data
          emptyDir: {}
---
apiVersion: v1
kind: Service
metadata:
  name: hairbake
  labels:
    app.kubernetes.io/name: hairbake
spec:
  selector:
    app.kubernetes.io/name: hairbake
    app.kubernetes.io/component: api
  ports:
    - name: http
      port: 8080
      targetPort: http
