# exception.yaml (OGC 18-062r2): RFC 7807 problem details
type: object
required: [type]
properties:
  type: {type: string}
  title: {type: string}
  status: {type: integer}
  detail: {type: string}
  instance: {type: string}
additionalProperties: true
