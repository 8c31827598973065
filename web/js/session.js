// Who is signed in, shared by the pages: `me` is GET /v1/me's answer ({project, role,
// token_id}); `canWrite` says whether the role may upload, start, cancel and retry (the API
// refuses those to a viewer anyway; the pages only hide what would be refused).

export const session = { me: null, canWrite: false };
