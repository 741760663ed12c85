# Training workers as a Kubernetes Job: `parallelism` pods, each one worker of farm `paper`
# running one job per CPU it requests. The worker identity's config and TLS files (from
# deploy/tls/make-lab) come from the Secret `wakeline-worker`:
#   kubectl create secret generic wakeline-worker \
#     --from-file=worker.json5=lab/clients/worker.json5 \
#     --from-file=ca.pem=lab/tls/ca.pem --from-file=worker.pem=lab/tls/worker.pem \
#     --from-file=worker-key.pem=lab/tls/worker-key.pem
# The config's TLS paths must then name /etc/wakeline/tls/… (make-lab --install-dir /etc/wakeline).
#   kubectl apply -f deploy/kubernetes/wakeline-workers.yaml
# Workers serve until the Job is deleted or its deadline passes; a pod that dies loses only its
# running jobs, which the coordinator sends to another worker.
apiVersion: batch/v1
kind: Job
metadata:
  name: wakeline-workers
spec:
  parallelism: 4
  completions: 4
  backoffLimit: 100
  activeDeadlineSeconds: 86400
  template:
    spec:
      restartPolicy: OnFailure
      containers:
        - name: worker
          image: wakeline:latest
          command: ["wakeline-trainer", "worker", "--pool", "paper",
                    "--node", "$(POD_NAME)", "--jobs", "2",
                    "--config", "/etc/wakeline/clients/worker.json5"]
          env:
            - name: POD_NAME
              valueFrom: { fieldRef: { fieldPath: metadata.name } }
            - name: RUST_LOG
              value: info,zenoh=warn
          resources:
            requests: { cpu: "2", memory: 2Gi }
            limits: { cpu: "2", memory: 4Gi }
          volumeMounts:
            - { name: lab, mountPath: /etc/wakeline/clients/worker.json5, subPath: worker.json5, readOnly: true }
            - { name: lab, mountPath: /etc/wakeline/tls/ca.pem, subPath: ca.pem, readOnly: true }
            - { name: lab, mountPath: /etc/wakeline/tls/worker.pem, subPath: worker.pem, readOnly: true }
            - { name: lab, mountPath: /etc/wakeline/tls/worker-key.pem, subPath: worker-key.pem, readOnly: true }
      volumes:
        - name: lab
          secret: { secretName: wakeline-worker, defaultMode: 0400 }
