# confClasses.yaml (OGC 18-062r2, /req/core/conformance-success)
type: object
required: [conformsTo]
properties:
  conformsTo:
    type: array
    items: {type: string}
