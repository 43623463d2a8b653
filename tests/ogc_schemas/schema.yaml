# schema.yaml (OGC 18-062r2): the OpenAPI 3.0 schema object an input or output declares; a
# keyword outside this list (`$defs`, `discriminator`, `const`, `prefixItems`...) is refused.
# The `reference.yaml` branch ({$ref: string}) is left out: a description must inline them.
type: object
additionalProperties: false
properties:
  title: {type: string}
  multipleOf: {type: number, minimum: 0}
  maximum: {type: number}
  exclusiveMaximum: {type: boolean}
  minimum: {type: number}
  exclusiveMinimum: {type: boolean}
  maxLength: {type: integer, minimum: 0}
  minLength: {type: integer, minimum: 0}
  pattern: {type: string}
  maxItems: {type: integer, minimum: 0}
  minItems: {type: integer, minimum: 0}
  uniqueItems: {type: boolean}
  maxProperties: {type: integer, minimum: 0}
  minProperties: {type: integer, minimum: 0}
  required:
    type: array
    items: {type: string}
    minItems: 1
    uniqueItems: true
  enum:
    type: array
    minItems: 1
  type: {type: string, enum: [array, boolean, integer, number, object, string]}
  not: {$ref: "schema.yaml"}
  allOf: {type: array, items: {$ref: "schema.yaml"}}
  oneOf: {type: array, items: {$ref: "schema.yaml"}}
  anyOf: {type: array, items: {$ref: "schema.yaml"}}
  items: {$ref: "schema.yaml"}
  properties:
    type: object
    additionalProperties: {$ref: "schema.yaml"}
  additionalProperties:
    oneOf:
      - {$ref: "schema.yaml"}
      - {type: boolean}
  description: {type: string}
  format: {type: string}
  default: {}
  nullable: {type: boolean}
  readOnly: {type: boolean}
  writeOnly: {type: boolean}
  example: {}
  deprecated: {type: boolean}
  contentMediaType: {type: string}
  contentEncoding: {type: string}
  contentSchema: {type: string}
