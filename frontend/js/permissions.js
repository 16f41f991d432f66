// What this site lets the signed-in person do with accounts and projects (from
// /auth/me), and what to say where it does not: who can allow it.

export function canCreateProjects(me) {
  return Boolean(me?.can_create_projects ?? me?.is_admin);
}

export function canInviteNewPeople(me) {
  return Boolean(me?.can_invite_new_people ?? me?.is_admin);
}

export const CREATE_PROJECT_HELP =
  "Only site administrators and the people they allow can create projects here. "
  + "Ask a site administrator to allow you (on their account screen, under Users), "
  + "or to create the project and add you to it.";

export const INVITE_HELP =
  "Only site administrators give sign-in links to new people here. Add the person by "
  + "email: if they have no account yet, one is made, and a site administrator sends "
  + "them a sign-in link (on their account screen, under Users). A site administrator "
  + "can also let project admins invite (setting SEAGRASS_PROJECT_ADMINS_MAY_INVITE).";
