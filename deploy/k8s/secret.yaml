# The bearer token of POST and DELETE (at least 16 characters) and the database password.
# Replace both before applying (or create the Secret from files: kubectl create secret generic).
apiVersion: v1
kind: Secret
metadata:
  name: hairbake
  labels:
    app.kubernetes.io/name: hairbake
type: Opaque
stringData:
  token: replace-with-a-long-random-token
  pgpassword: replace-with-the-database-password
