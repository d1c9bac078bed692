# Settings every hairbake process of the farm shares (the README's table of HAIRBAKE_* variables).
# The database URL carries no password: it comes from the Secret as PGPASSWORD.
apiVersion: v1
kind: ConfigMap
metadata:
  name: hairbake
  labels:
    app.kubernetes.io/name: hairbake
data:
  HAIRBAKE_DATABASE: postgres://hairbake@postgres:5432/hairbake
  HAIRBAKE_STORE: file:///store
  HAIRBAKE_LEASE: "30"
  HAIRBAKE_DATA: /var/lib/hairbake/data
