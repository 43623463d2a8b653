# jobList.yaml (OGC 18-062r2, /req/job-list/job-list-success)
type: object
required: [jobs, links]
properties:
  jobs:
    type: array
    items: {$ref: "statusInfo.yaml"}
  links:
    type: array
    items: {$ref: "link.yaml"}
