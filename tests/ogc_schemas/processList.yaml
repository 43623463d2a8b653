# processList.yaml (OGC 18-062r2, /req/core/process-list-success)
type: object
required: [processes, links]
properties:
  processes:
    type: array
    items: {$ref: "processSummary.yaml"}
  links:
    type: array
    items: {$ref: "link.yaml"}
