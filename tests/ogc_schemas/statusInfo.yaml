# statusInfo.yaml (OGC 18-062r2, /req/core/job-success, /req/core/process-execute-async)
type: object
required: [jobID, status, type]
properties:
  processID: {type: string}
  type: {type: string, enum: [process]}
  jobID: {type: string}
  status: {$ref: "statusCode.yaml"}
  message: {type: string}
  created: {type: string, format: date-time}
  started: {type: string, format: date-time}
  finished: {type: string, format: date-time}
  updated: {type: string, format: date-time}
  progress: {type: integer, minimum: 0, maximum: 100}
  links:
    type: array
    items: {$ref: "link.yaml"}
