apiVersion: v1
kind: Service
metadata:
  name: flowdepth
  labels:
    app.kubernetes.io/name: flowdepth
    app.kubernetes.io/component: server
spec:
  type: ClusterIP
  selector:
    app.kubernetes.io/name: flowdepth
    app.kubernetes.io/component: server
  ports:
    - name: http
      port: 80
      targetPort: http
      protocol: TCP
      appProtocol: http
    # gRPC (HTTP/2 without TLS) on the same container port.
    - name: grpc
      port: 50051
      targetPort: http
      protocol: TCP
      appProtocol: kubernetes.io/h2c
