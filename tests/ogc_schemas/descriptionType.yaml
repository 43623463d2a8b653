# descriptionType.yaml (OGC 18-062r2); metadata items after metadata.yaml
type: object
properties:
  title: {type: string}
  description: {type: string}
  keywords:
    type: array
    items: {type: string}
  metadata:
    type: array
    items:
      type: object
      properties:
        title: {type: string}
        role: {type: string}
        href: {type: string}
