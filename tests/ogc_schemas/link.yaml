# link.yaml (OGC 18-062r2); `length` is the link's size in bytes as in OGC API - Common
type: object
required: [href]
properties:
  href: {type: string}
  rel: {type: string}
  type: {type: string}
  hreflang: {type: string}
  title: {type: string}
  length: {type: integer, minimum: 0}
