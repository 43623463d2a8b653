# landingPage.yaml (OGC 18-062r2, /req/core/landingpage-success)
type: object
required: [links]
properties:
  title: {type: string}
  description: {type: string}
  links:
    type: array
    items: {$ref: "link.yaml"}
